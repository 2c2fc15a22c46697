"""Whole-body tracking shared by the controller and the robot bridge's standby.

A :class:`~tracking.tracker.Tracker` turns the robot state and a
:class:`~tracking.reference.ReferenceTarget` into joint position targets at the control
rate: TWIST2 (:mod:`tracking.twist2`), mjlab/BeyondMimic-convention ONNX policies
(:mod:`tracking.mjlab_onnx`) and a joint-space PD pass-through (:mod:`tracking.pd`).
Each tracker has a config dataclass and is built from it (:func:`make_tracker`). Nothing
heavy happens at import: onnxruntime loads when a policy is.
"""

from tracking.mjlab_onnx import MjlabConfig
from tracking.pd import PassThroughConfig
from tracking.reference import ReferenceTarget
from tracking.tracker import Tracker, available_trackers, make_tracker, register_tracker
from tracking.twist2 import Twist2Config

__all__ = [
    "MjlabConfig",
    "PassThroughConfig",
    "ReferenceTarget",
    "Tracker",
    "Twist2Config",
    "available_trackers",
    "make_tracker",
    "register_tracker",
]
