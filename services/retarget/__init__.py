"""Retargeting: human (or decoded) keypoints to 36-D G1 references — SKR and the GMR-style baseline.

Nothing heavy happens at import: the robot model is built when a retargeter is made, and
the GMR baseline (mink, MuJoCo) is imported only when asked for by name.
"""

from services.retarget.base import (
    InvalidKeypointError,
    MissingKeypointError,
    Retargeter,
    RetargetResult,
    UnreachableKeypointError,
    available_retargeters,
    make_retargeter,
    register_retargeter,
    validate_keypoints,
)
from services.retarget.resample import (
    CONTROL_DT_S,
    ReferenceResampler,
    StampOrderError,
    interpolate_references,
    slerp,
)
from services.retarget.skr import (
    KeypointOffset,
    SkrConfig,
    SkrRetargeter,
    human_from_robot_poses,
    targets_from_pelvis_frame,
)

__all__ = [
    "CONTROL_DT_S",
    "InvalidKeypointError",
    "KeypointOffset",
    "MissingKeypointError",
    "ReferenceResampler",
    "RetargetResult",
    "Retargeter",
    "SkrConfig",
    "SkrRetargeter",
    "StampOrderError",
    "UnreachableKeypointError",
    "available_retargeters",
    "human_from_robot_poses",
    "interpolate_references",
    "make_retargeter",
    "register_retargeter",
    "slerp",
    "targets_from_pelvis_frame",
    "validate_keypoints",
]


def __getattr__(name: str):  # GmrConfig / GmrRetargeter on demand (imports mink)
    if name in ("GmrConfig", "GmrRetargeter"):
        from services.retarget import gmr

        return getattr(gmr, name)
    raise AttributeError(f"module 'services.retarget' has no attribute {name!r}")
