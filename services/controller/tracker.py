"""The tracker interface: reference + robot state in, PD targets out. Registry by name."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Callable, TypeVar

import numpy as np

from common.errors import ConfigError
from common.messages import RobotState
from services.controller.reference import ReferenceTarget

__all__ = ["Tracker", "available_trackers", "make_tracker", "register_tracker"]

_REGISTRY: dict[str, Callable[..., Tracker]] = {}
T = TypeVar("T", bound=type)


def register_tracker(name: str) -> Callable[[T], T]:
    """Class decorator: make a tracker constructible as ``make_tracker(name, ...)``."""

    def deco(cls: T) -> T:
        _REGISTRY[name] = cls
        cls.name = name  # type: ignore[attr-defined]
        return cls

    return deco


def _load_builtin() -> None:
    from services.controller import mjlab_onnx, pd, twist2  # noqa: F401


def available_trackers() -> tuple[str, ...]:
    _load_builtin()
    return tuple(sorted(_REGISTRY))


def make_tracker(name: str, **kwargs: Any) -> Tracker:
    """Build the tracker registered as ``name`` (``"twist2"``, ``"mjlab"``, ``"pd"``).

    Raises:
        ConfigError: unknown name (the message lists the valid ones) or bad arguments.
    """
    _load_builtin()
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"tracker {name!r} does not exist; available trackers: "
                          f"{', '.join(sorted(_REGISTRY))}") from None
    return factory(**kwargs)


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
