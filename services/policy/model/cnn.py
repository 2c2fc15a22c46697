"""A small convolutional image encoder trainable from scratch (CPU, simulation).

Strided Conv -> GroupNorm -> ReLU stages halve the image five times (224 -> 7); the final
map is flattened into a linear layer, so the feature keeps *where* things are in the
image (global average pooling would throw that away).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["SmallCNN"]


class SmallCNN(nn.Module):
    """Image (B, 3, S, S) -> feature (B, out_dim).

    Args:
        image_size: Input side [px]; must be divisible by 2 ** len(channels).
        channels: Channels of each stride-2 stage.
        out_dim: Feature width.
    """

    def __init__(
        self,
        image_size: int = 224,
        channels: Sequence[int] = (16, 32, 32, 64, 64),
        out_dim: int = 128,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [
                nn.Conv2d(c_in, c, 3, 2, 1),
                nn.GroupNorm(min(8, c), c),
                nn.ReLU(inplace=True),
            ]
            c_in = c
        self.body = nn.Sequential(*layers)
        side = image_size // 2 ** len(channels)
        if side < 1 or image_size % 2 ** len(channels):
            raise ValueError(f"image_size {image_size} must be divisible by {2 ** len(channels)}")
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(c_in * side * side, out_dim),
            nn.ReLU(inplace=True),
            nn.Linear(out_dim, out_dim),
        )
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))
