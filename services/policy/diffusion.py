"""The diffusion policy: observation encoder + conditional U-Net, DDPM training, DDIM sampling, EMA.

As Diffusion Policy: a squared-cosine DDPM noise schedule (100 steps), the network
predicts the noise (epsilon), the loss is its MSE, inference runs DDIM (eta = 0) over a
configurable number of steps with the predicted clean sample clipped to [-1, 1] (every
action dim lives there: normalized translations and widths, and 6-D rotation entries).
The global condition is the image features of the left and right wrist views
concatenated with the normalized 3-frame q_low history; the U-Net adds the step
embedding. Normalizers live in the module as buffers, so every checkpoint carries them.
"""

from __future__ import annotations

import copy
import math
from typing import Generic, TypeVar

import numpy as np
import torch
from torch import nn

from services.policy.action import ActionLayout
from services.policy.config import PolicyConfig
from services.policy.model.cnn import SmallCNN
from services.policy.model.dinov2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    dinov2_vits14,
    load_dinov2_state_dict,
)
from services.policy.model.unet import ConditionalUnet1D
from services.policy.normalizer import Normalizer

__all__ = ["EMA", "DiffusionPolicy", "cosine_alphas_cumprod", "ddim_timesteps"]

NUM_CAMERAS = 2  # left, right
Q_LOW_DIM = 15


def cosine_alphas_cumprod(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Cumulative alphas of the squared-cosine schedule (Nichol & Dhariwal; diffusers'
    squaredcos_cap_v2)."""

    def f(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = torch.tensor(
        [min(1 - f((i + 1) / steps) / f(i / steps), max_beta) for i in range(steps)],
        dtype=torch.float64,
    )
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_timesteps(train_steps: int, inference_steps: int) -> list[int]:
    """Descending DDIM timesteps, evenly spaced ("leading", as diffusers' DDIMScheduler)."""
    ratio = train_steps // inference_steps
    return [i * ratio for i in reversed(range(inference_steps))]


class DiffusionPolicy(nn.Module):
    """eps-prediction diffusion policy over (H, K*9+2) action chunks.

    Args:
        cfg: Model config.
        action_norm: Action normalizer (translations and widths scaled, rotations not).
        q_low_norm: Normalizer of the 15-D q_low.
        keypoint_box: (K, 2, 3) where the training chunks put each keypoint, lowest and
            highest, in the query-time pelvis frame [m]
            (:meth:`~services.policy.dataset.PolicyDataset.keypoint_box`); None: unbounded.
            Deployment keeps the decoded targets within it.
    """

    # Buffers (register_buffer in __init__), declared for type checkers.
    action_scale: torch.Tensor
    action_offset: torch.Tensor
    q_low_scale: torch.Tensor
    q_low_offset: torch.Tensor
    image_mean: torch.Tensor
    image_std: torch.Tensor
    alphas_cumprod: torch.Tensor

    def __init__(
        self,
        cfg: PolicyConfig,
        action_norm: Normalizer | None = None,
        q_low_norm: Normalizer | None = None,
        keypoint_box: np.ndarray | None = None,
    ):
        super().__init__()
        self.cfg = cfg
        self.keypoint_box = keypoint_box
        self.layout = ActionLayout(cfg.num_keypoints, cfg.horizon)
        action_norm = action_norm or Normalizer.identity(cfg.action_dim)
        q_low_norm = q_low_norm or Normalizer.identity(Q_LOW_DIM)
        for name, norm in (("action", action_norm), ("q_low", q_low_norm)):
            self.register_buffer(f"{name}_scale", torch.from_numpy(norm.scale).float())
            self.register_buffer(f"{name}_offset", torch.from_numpy(norm.offset).float())
        if cfg.encoder == "cnn":
            self.encoder: nn.Module = SmallCNN(cfg.image_size, cfg.cnn_channels, cfg.feature_dim)
        else:
            self.encoder = dinov2_vits14()
            if cfg.dinov2_weights:
                load_dinov2_state_dict(self.encoder, cfg.dinov2_weights)
        if cfg.freeze_encoder:
            self.encoder.requires_grad_(False)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        global_dim = NUM_CAMERAS * self.encoder.out_dim + cfg.q_low_history * Q_LOW_DIM
        self.unet = ConditionalUnet1D(
            cfg.action_dim,
            global_dim,
            cfg.step_embed_dim,
            cfg.down_dims,
            cfg.kernel_size,
            cfg.n_groups,
        )
        self.register_buffer("alphas_cumprod", cosine_alphas_cumprod(cfg.train_timesteps).float())

    # ------------------------------------------------------------------ normalizers
    def action_normalizer(self) -> Normalizer:
        return Normalizer(
            self.action_scale.double().cpu().numpy(), self.action_offset.double().cpu().numpy()
        )

    def q_low_normalizer(self) -> Normalizer:
        return Normalizer(
            self.q_low_scale.double().cpu().numpy(), self.q_low_offset.double().cpu().numpy()
        )

    # ------------------------------------------------------------------ observation
    def encode_obs(self, images: torch.Tensor, q_low: torch.Tensor) -> torch.Tensor:
        """Global condition (B, G).

        Args:
            images: (B, 2, 3, S, S) uint8 RGB, left then right.
            q_low: (B, T, 15) lower-body joint history [rad], oldest first.
        """
        b = images.shape[0]
        x = images.reshape(b * NUM_CAMERAS, *images.shape[2:]).float().div_(255.0)
        x = (x - self.image_mean) / self.image_std
        feats = self.encoder(x).reshape(b, -1)
        q = q_low.float() * self.q_low_scale + self.q_low_offset
        return torch.cat([feats, q.reshape(b, -1)], dim=-1)

    # ------------------------------------------------------------------ training
    def loss(
        self,
        images: torch.Tensor,
        q_low: torch.Tensor,
        actions: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDPM denoising loss on normalized actions (B, H, D): MSE of the predicted noise
        (``epsilon``) or of the predicted clean chunk (``sample``)."""
        cond = self.encode_obs(images, q_low)
        x0 = actions.float() * self.action_scale + self.action_offset
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        t = torch.randint(
            0, self.cfg.train_timesteps, (x0.shape[0],), generator=generator, device=x0.device
        )
        a = self.alphas_cumprod[t].view(-1, 1, 1)
        noisy = a.sqrt() * x0 + (1 - a).sqrt() * noise
        target = noise if self.cfg.prediction_type == "epsilon" else x0
        return nn.functional.mse_loss(self.unet(noisy, t, cond), target)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample(
        self,
        images: torch.Tensor,
        q_low: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Denoised, unnormalized action chunks (B, H, D) by DDIM with ``steps`` steps."""
        steps = steps or self.cfg.inference_steps
        cond = self.encode_obs(images, q_low)
        b = cond.shape[0]
        x = torch.randn(
            (b, self.cfg.horizon, self.cfg.action_dim), generator=generator, device=cond.device
        )
        ts = ddim_timesteps(self.cfg.train_timesteps, steps)
        ac = self.alphas_cumprod
        for i, t in enumerate(ts):
            out = self.unet(x, torch.full((b,), t, device=x.device, dtype=torch.long), cond)
            a_t = ac[t]
            a_prev = ac[ts[i + 1]] if i + 1 < len(ts) else torch.ones((), device=x.device)
            x0 = (
                (x - (1 - a_t).sqrt() * out) / a_t.sqrt()
                if self.cfg.prediction_type == "epsilon"
                else out
            )
            x0 = x0.clamp(-1.0, 1.0)
            eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return (x - self.action_offset) / self.action_scale


ModelT = TypeVar("ModelT", bound=nn.Module)


class EMA(Generic[ModelT]):
    """Exponential moving average of a model's weights (Diffusion Policy's EMAModel).

    decay = 1 - (1 + step) ** -power, clipped to [0, max_value]: a short memory early in
    training, 0.9999 late.
    """

    def __init__(self, model: ModelT, power: float = 0.75, max_value: float = 0.9999):
        self.model: ModelT = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_value = power, max_value
        self.step = 0

    def decay(self) -> float:
        return min(max(1.0 - (1.0 + self.step) ** -self.power, 0.0), self.max_value)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            if p.requires_grad:
                e.mul_(d).add_(p.detach(), alpha=1.0 - d)
            else:
                e.copy_(p.detach())
        for e, b in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(b)
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])
