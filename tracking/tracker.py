"""The tracker interface: reference + robot state in, PD targets out; registry by config type."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from common.messages import RobotState
from common.registry import Registry
from tracking.reference import ReferenceTarget

__all__ = ["Tracker", "available_trackers", "make_tracker", "register_tracker"]


_TRACKERS: Registry[Tracker] = Registry(
    ("tracker", "trackers"), ("tracking.mjlab_onnx", "tracking.pd", "tracking.twist2")
)
#: Class decorator ``@register_tracker(name, ConfigType)``: ``make_tracker(config)`` builds it.
register_tracker = _TRACKERS.register
available_trackers = _TRACKERS.available
#: Build the tracker of a config (Twist2Config, MjlabConfig, PassThroughConfig); ConfigError
#: lists the valid ones.
make_tracker = _TRACKERS.make


class Tracker(ABC):
    """A whole-body tracker run at the control rate.

    Attributes:
        default_joint_pos: q0 of q_des = q0 + s ⊙ clip(a, −a_max, a_max), SDK order [rad].
        kp: Joint stiffness sent with every command [N m/rad].
        kd: Joint damping sent with every command [N m s/rad].
        control_dt_s: The control period the tracker was trained at [s].
    """

    name: str = ""
    default_joint_pos: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    control_dt_s: float = 0.02

    @abstractmethod
    def reset(self) -> None:
        """Forget history (observation buffers, previous action)."""

    @abstractmethod
    def step(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        """One control tick: the joint position targets q_des (29, SDK order) [rad]."""

    @property
    def last_inference_s(self) -> float:
        """Duration of the last policy inference [s] (0 for analytic trackers)."""
        return 0.0
