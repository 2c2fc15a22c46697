"""High-level diffusion policy (paper section "High-Level: Diffusion Policy").

Public surface: the action space (:class:`ActionLayout`, :func:`encode_chunk`,
:func:`decode_chunk`), :class:`Normalizer` and the configs; the model
(:class:`services.policy.diffusion.DiffusionPolicy`, which loads torch) and the latency
tools come from their own modules. Entry points: ``python -m services.policy`` (inference
service), ``python -m services.policy.train``, ``python -m services.policy.dataset`` (mcap
export), ``python -m services.policy.calibrate``. Nothing heavy happens at import time.
"""

from services.policy.action import ActionLayout, decode_chunk, encode_chunk, in_pelvis_frame
from services.policy.config import PolicyConfig, ServiceConfig, TrainConfig
from services.policy.normalizer import Normalizer

__all__ = [
    "ActionLayout",
    "Normalizer",
    "PolicyConfig",
    "ServiceConfig",
    "TrainConfig",
    "decode_chunk",
    "encode_chunk",
    "in_pelvis_frame",
]
