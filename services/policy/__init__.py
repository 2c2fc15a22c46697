"""High-level diffusion policy (paper section "High-Level: Diffusion Policy").

Public surface: the action space (:class:`ActionLayout`, :func:`encode_chunk`,
:func:`decode_chunk`), :class:`Normalizer`, :class:`DiffusionPolicy`, the configs, and
the latency tools. Entry points: ``python -m services.policy`` (inference service),
``python -m services.policy.train``, ``python -m services.policy.dataset`` (mcap export),
``python -m services.policy.calibrate``. Nothing heavy happens at import time.
"""

from typing import TYPE_CHECKING

from services.policy.action import ActionLayout, decode_chunk, encode_chunk, in_pelvis_frame
from services.policy.config import PolicyConfig, ServiceConfig, TrainConfig
from services.policy.normalizer import Normalizer

if TYPE_CHECKING:  # the name type checkers see; at run time __getattr__ loads it
    from services.policy.diffusion import DiffusionPolicy

__all__ = [
    "ActionLayout",
    "DiffusionPolicy",
    "Normalizer",
    "PolicyConfig",
    "ServiceConfig",
    "TrainConfig",
    "decode_chunk",
    "encode_chunk",
    "in_pelvis_frame",
]


def __getattr__(name: str):
    if name == "DiffusionPolicy":
        from services.policy.diffusion import DiffusionPolicy

        return DiffusionPolicy
    raise AttributeError(name)
