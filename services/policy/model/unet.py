"""Conditional 1-D temporal U-Net of Diffusion Policy (Chi et al. 2023).

Same structure as ``ConditionalUnet1D`` of real-stanford/diffusion_policy: residual
blocks of two Conv1d -> GroupNorm -> Mish layers, each block modulated by FiLM (a
per-channel scale and bias predicted from the global condition = diffusion-step
embedding ++ observation feature), down/up-sampling by strided / transposed convs, skip
connections between the two paths.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ConditionalResidualBlock1D", "ConditionalUnet1D", "Conv1dBlock", "SinusoidalPosEmb"]


class SinusoidalPosEmb(nn.Module):
    """Transformer sinusoidal embedding of the (integer) diffusion step."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int = 8):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks, FiLM between them, 1x1 residual projection when channels change."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, kernel_size: int = 5, n_groups: int = 8
    ):
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(c_in, c_out, kernel_size, n_groups),
                Conv1dBlock(c_out, c_out, kernel_size, n_groups),
            ]
        )
        self.out_channels = c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        film = self.cond_encoder(cond).reshape(cond.shape[0], 2, self.out_channels, 1)
        out = film[:, 0] * out + film[:, 1]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """Noise-prediction network eps(x_k, k, obs).

    Args:
        input_dim: Action dim (47 for K5).
        global_cond_dim: Observation feature dim.
        diffusion_step_embed_dim: Width of the step embedding.
        down_dims: Channels per level; the horizon is halved len(down_dims) - 1 times,
            so it must be divisible by 2 ** (len(down_dims) - 1) (48 with 3 levels: yes).
        kernel_size: Temporal conv kernel.
        n_groups: GroupNorm groups (divides every entry of down_dims).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        dims = [input_dim, *down_dims]
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed),
            nn.Linear(dsed, dsed * 4),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed),
        )
        cond_dim = dsed + global_cond_dim
        in_out = list(itertools.pairwise(dims))

        def block(a: int, b: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(a, b, cond_dim, kernel_size, n_groups)

        self.down_modules = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        block(a, b),
                        block(b, b),
                        nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up_modules = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            self.up_modules.append(
                nn.ModuleList(
                    [
                        block(2 * b, a),
                        block(a, a),
                        nn.ConvTranspose1d(a, a, 4, 2, 1),
                    ]
                )
            )
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups), nn.Conv1d(start, input_dim, 1)
        )
        self.down_factor = 2 ** (len(down_dims) - 1)

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """sample (B, H, D), timestep (B,) or scalar, global_cond (B, G) -> (B, H, D)."""
        if sample.shape[1] % self.down_factor:
            raise ValueError(f"horizon {sample.shape[1]} is not divisible by {self.down_factor}")
        if not torch.is_tensor(timestep) or timestep.ndim == 0:
            timestep = torch.as_tensor(timestep, device=sample.device).reshape(1)
        timestep = timestep.expand(sample.shape[0])
        cond = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        # Each level is a ModuleList of three (torch types its entries as Module).
        for res1, res2, down in self.down_modules:  # pyright: ignore[reportGeneralTypeIssues]
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, cond)
        for res1, res2, up in self.up_modules:  # pyright: ignore[reportGeneralTypeIssues]
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)
