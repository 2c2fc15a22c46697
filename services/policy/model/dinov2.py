"""DINOv2 ViT-S/14 in plain torch, loading the official checkpoint's state_dict.

Module and parameter names follow facebookresearch/dinov2 (``dinov2_vits14``, built with
``block_chunks=0``): ``cls_token``, ``pos_embed`` (1, 1 + 37*37, 384) for the 518-pixel
pretraining resolution, ``mask_token``, ``patch_embed.proj``, ``blocks.N.{norm1, attn.qkv,
attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, ls2.gamma}``, ``norm``. The positional
embedding is bicubically interpolated to the input's patch grid (16 x 16 for 224 pixels)
as the official ``interpolate_pos_encoding`` does (with its 0.1 offset). Weights load from a
local file the user gives; nothing downloads.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.errors import AssetError

__all__ = ["DinoV2", "dinov2_vits14", "load_dinov2_state_dict"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, patch_size, patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = (
            self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        )
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(nn.Module):
    """DINOv2 vision transformer; ``forward`` returns the normalized CLS token (B, embed_dim).

    Args:
        patch_size: 14 for the ``*14`` models.
        embed_dim, depth, num_heads: 384, 12, 6 for ViT-S.
        pretrain_size: Image size the positional embedding was trained for (518).
    """

    def __init__(
        self,
        patch_size: int = 14,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        pretrain_size: int = 518,
    ):
        super().__init__()
        self.patch_size = patch_size
        self.embed_dim = self.out_dim = embed_dim
        grid = pretrain_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # in the checkpoint; unused here
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        self._pos_cache: dict[tuple[int, int], torch.Tensor] = {}

    def interpolate_pos_encoding(self, h_patches: int, w_patches: int) -> torch.Tensor:
        """Positional embedding (1, 1 + h*w, D) for an h x w patch grid."""
        n = self.pos_embed.shape[1] - 1
        m = int(math.sqrt(n))
        if (h_patches, w_patches) == (m, m):
            return self.pos_embed
        if not self.training and (h_patches, w_patches) in self._pos_cache:
            return self._pos_cache[(h_patches, w_patches)]
        pos = self.pos_embed.float()
        patch = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        patch = F.interpolate(
            patch, scale_factor=((h_patches + 0.1) / m, (w_patches + 0.1) / m), mode="bicubic"
        )
        patch = patch.permute(0, 2, 3, 1).reshape(1, h_patches * w_patches, -1)
        out = torch.cat([pos[:, :1], patch], dim=1).to(self.pos_embed.dtype)
        if not self.training and not torch.is_grad_enabled():
            self._pos_cache[(h_patches, w_patches)] = out
        return out

    def train(self, mode: bool = True) -> DinoV2:
        self._pos_cache.clear()
        return super().train(mode)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized tokens (B, 1 + N, D) of images (B, 3, H, W), ImageNet-normalized."""
        b, _, h, w = x.shape
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(h // self.patch_size, w // self.patch_size)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_tokens(x)[:, 0]

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        self._pos_cache.clear()
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


def dinov2_vits14() -> DinoV2:
    """The ViT-S/14 architecture of the official ``dinov2_vits14`` (random weights)."""
    return DinoV2(patch_size=14, embed_dim=384, depth=12, num_heads=6)


def load_dinov2_state_dict(model: DinoV2, path: str | Path) -> None:
    """Load an official DINOv2 checkpoint file (a plain state_dict) strictly.

    Raises:
        AssetError: the file is missing or its keys/shapes are not this architecture's.
    """
    path = Path(path)
    if not path.is_file():
        raise AssetError(
            f"DINOv2 weights {path} do not exist; download dinov2_vits14_pretrain.pth "
            "once and pass its local path (nothing downloads at run time)"
        )
    state = torch.load(path, map_location="cpu", weights_only=True)
    if "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise AssetError(f"{path} is not a DINOv2 ViT-S/14 state_dict: {err}") from None
