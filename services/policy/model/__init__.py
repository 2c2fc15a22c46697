"""Networks of the diffusion policy: the 1-D conditional U-Net and the image encoders."""

from services.policy.model.cnn import SmallCNN
from services.policy.model.dinov2 import DinoV2, dinov2_vits14, load_dinov2_state_dict
from services.policy.model.unet import (
    ConditionalResidualBlock1D,
    ConditionalUnet1D,
    SinusoidalPosEmb,
)

__all__ = [
    "ConditionalResidualBlock1D",
    "ConditionalUnet1D",
    "DinoV2",
    "SinusoidalPosEmb",
    "SmallCNN",
    "dinov2_vits14",
    "load_dinov2_state_dict",
]
