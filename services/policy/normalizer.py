"""Min-max normalization to [-1, 1] of selected dims; the rest pass through unscaled.

Actions: every dim is scaled, the 6-D rotation components included
(:func:`services.policy.dataset.fit_normalizers`). ``x_n = x * scale + offset`` with the exact
inverse ``x = (x_n - offset) / scale``; the parameters are plain tensors so that a
checkpoint (``torch.load(weights_only=True)``) carries them.
"""

from __future__ import annotations

import numpy as np
import torch

from common.errors import ConfigError

__all__ = ["Normalizer"]


class Normalizer:
    """Affine per-dim normalizer fitted by min-max.

    Args:
        scale: (D,) multiplier; 1 where a dim is not scaled.
        offset: (D,) added after scaling; 0 where a dim is not scaled.
    """

    def __init__(self, scale: np.ndarray, offset: np.ndarray):
        self.scale = np.asarray(scale, dtype=np.float64)
        self.offset = np.asarray(offset, dtype=np.float64)
        if self.scale.shape != self.offset.shape or self.scale.ndim != 1:
            raise ConfigError(
                f"normalizer scale {self.scale.shape} and offset {self.offset.shape} must be"
                " equal 1-D"
            )
        if np.any(self.scale == 0) or not np.all(np.isfinite(self.scale)):
            raise ConfigError("normalizer scale must be finite and non-zero")

    @classmethod
    def fit(
        cls,
        data: np.ndarray,
        mask: np.ndarray | None = None,
        range_eps: float = 1e-4,
        pin_narrow: bool = False,
        min_span: float = 0.0,
    ) -> Normalizer:
        """Fit on samples (..., D): masked dims map [min, max] to [-1, 1].

        A dim whose range is below ``range_eps`` is centred and, by default, left unscaled
        (Diffusion Policy's choice), so that a constant input dim stays finite. With
        ``pin_narrow`` (for outputs) it is scaled by ``2 / range_eps`` instead: a clipped
        prediction in [-1, 1] then stays within ``range_eps / 2`` of what the data held.
        ``min_span`` (for inputs) widens every narrower range to that span about its
        centre: an input that hardly varies in the data (a standing task's knee, 3 mrad)
        would otherwise be scaled so that a deviation of its noise's size at deployment
        lands far outside [-1, 1].
        """
        flat = np.asarray(data, dtype=np.float64).reshape(-1, np.shape(data)[-1])
        d = flat.shape[1]
        mask = np.ones(d, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        mid, half = (lo + hi) / 2.0, np.maximum(hi - lo, min_span) / 2.0
        lo, hi = mid - half, mid + half
        span = hi - lo
        wide = span >= range_eps
        scale = np.where(
            wide, 2.0 / np.where(wide, span, 1.0), 2.0 / range_eps if pin_narrow else 1.0
        )
        offset = np.where(wide, -1.0 - lo * scale, -(lo + hi) / 2.0 * scale)
        return cls(np.where(mask, scale, 1.0), np.where(mask, offset, 0.0))

    @classmethod
    def identity(cls, dim: int) -> Normalizer:
        return cls(np.ones(dim), np.zeros(dim))

    @property
    def dim(self) -> int:
        return self.scale.shape[0]

    def normalize(self, x):
        """Works on numpy arrays and torch tensors (..., D)."""
        if isinstance(x, torch.Tensor):
            return x * torch.as_tensor(
                self.scale, dtype=x.dtype, device=x.device
            ) + torch.as_tensor(self.offset, dtype=x.dtype, device=x.device)
        return np.asarray(x, dtype=np.float64) * self.scale + self.offset

    def unnormalize(self, x):
        if isinstance(x, torch.Tensor):
            return (
                x - torch.as_tensor(self.offset, dtype=x.dtype, device=x.device)
            ) / torch.as_tensor(self.scale, dtype=x.dtype, device=x.device)
        return (np.asarray(x, dtype=np.float64) - self.offset) / self.scale

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "scale": torch.from_numpy(self.scale.copy()),
            "offset": torch.from_numpy(self.offset.copy()),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> Normalizer:
        return cls(state["scale"].double().numpy(), state["offset"].double().numpy())
