"""The retargeter interface shared by SKR and the GMR-style baseline, and their registry.

A retargeter turns one frame of human keypoints (a :class:`~common.messages.KeypointFrame`,
layout K5 or K7 in the order of :mod:`common.g1`) into a :class:`RetargetResult`: the 36-D robot
reference, q_low and per-keypoint residuals. It keeps the previous solution as its warm
start; :meth:`Retargeter.reset` starts a new demonstration. A backend is built from its
config (:func:`make_retargeter`), never by an if/elif chain in a service.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from common.errors import RetargetError
from common.g1 import LOWER_BODY_INDICES, Keypoint
from common.messages import KeypointFrame
from common.registry import Registry

__all__ = [
    "InvalidKeypointError",
    "MissingKeypointError",
    "RetargetResult",
    "Retargeter",
    "UnreachableKeypointError",
    "available_retargeters",
    "make_retargeter",
    "register_retargeter",
    "validate_keypoints",
]


class MissingKeypointError(RetargetError):
    """A keypoint of the layout is absent (masked out or not tracked)."""


class InvalidKeypointError(RetargetError):
    """A keypoint holds NaN/inf or a quaternion that is not of unit norm."""


class UnreachableKeypointError(RetargetError):
    """A keypoint target is absurdly far from the pelvis (tracking glitch, bad calibration)."""


@dataclass(frozen=True)
class RetargetResult:
    """What one solve produced, good or not; check :attr:`ok` before using :attr:`q`.

    Attributes:
        q: (36,) reference [root_pos (3) m, root_quat wxyz (4), joints (29) rad, SDK order].
        keypoints: The layout the residuals refer to.
        targets: (K, 4, 4) robot-frame keypoint targets the IK was given.
        pos_residual_m: (K,) distance between each target and the robot keypoint [m].
        rot_residual_rad: (K,) angle between each target and the robot keypoint [rad].
        iterations: Gauss-Newton (or QP) iterations per stage.
        converged: The final stage (which holds every task) stopped on its tolerances, not on
            its iteration cap.
        ok: The residuals are within the retargeter's acceptance bounds; a reference with
            ok False must be flagged downstream, never used silently.
        solve_time_s: Wall time of the solve [s].
    """

    q: np.ndarray
    keypoints: tuple[Keypoint, ...]
    targets: np.ndarray
    pos_residual_m: np.ndarray
    rot_residual_rad: np.ndarray
    iterations: tuple[int, ...]
    converged: bool
    ok: bool
    solve_time_s: float = 0.0

    @property
    def q_low(self) -> np.ndarray:
        """(15,) lower-body joints of the paper: 12 leg joints then 3 waist joints [rad]."""
        return self.q[7:][list(LOWER_BODY_INDICES)]

    @property
    def root_pos_m(self) -> np.ndarray:
        return self.q[0:3]

    @property
    def root_quat_wxyz(self) -> np.ndarray:
        return self.q[3:7]

    @property
    def joints_rad(self) -> np.ndarray:
        return self.q[7:]


def validate_keypoints(
    frame: KeypointFrame, keypoints: tuple[Keypoint, ...], quat_norm_tol: float = 1e-2
) -> None:
    """Raise a typed :class:`RetargetError` if ``frame`` cannot be retargeted onto ``keypoints``.

    Missing keypoints (wrong count or ``valid`` False), NaN/inf and quaternions whose norm
    is off 1 by more than ``quat_norm_tol`` (zero quaternions included) are rejected.
    """
    k = len(keypoints)
    pos, quat = np.asarray(frame.pos_m), np.asarray(frame.quat)
    if pos.shape != (k, 3) or quat.shape != (k, 4):
        raise MissingKeypointError(
            f"layout K{k} needs positions ({k}, 3) and quaternions ({k}, 4), got {pos.shape} and"
            f" {quat.shape}; order: {', '.join(kp.value for kp in keypoints)}"
        )
    if frame.valid is not None:
        valid = np.asarray(frame.valid, dtype=bool).reshape(-1)
        if valid.shape != (k,):
            raise MissingKeypointError(f"valid mask must have shape ({k},), got {valid.shape}")
        if not valid.all():
            missing = [kp.value for kp, v in zip(keypoints, valid, strict=True) if not v]
            raise MissingKeypointError(f"keypoints missing: {', '.join(missing)}")
    if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
        bad = [
            kp.value
            for kp, p, r in zip(keypoints, pos, quat, strict=True)
            if not (np.isfinite(p).all() and np.isfinite(r).all())
        ]
        raise InvalidKeypointError(f"keypoints hold NaN/inf: {', '.join(bad)}")
    norms = np.sqrt(np.einsum("ij,ij->i", quat, quat))
    if np.any(np.abs(norms - 1.0) > quat_norm_tol):
        bad = [
            f"{kp.value} (|q|={n:.3g})"
            for kp, n in zip(keypoints, norms, strict=True)
            if abs(n - 1.0) > quat_norm_tol
        ]
        raise InvalidKeypointError(f"quaternions are not of unit norm: {', '.join(bad)}")


class Retargeter(ABC):
    """Human keypoints in, robot reference out. Stateful: it warm-starts from its last solution."""

    name: str = ""

    @abstractmethod
    def reset(self, q: np.ndarray | None = None) -> None:
        """Start a new demonstration: forget the alignment, warm-start from ``q`` (36-D) or a
        nominal pose."""

    @property
    @abstractmethod
    def q(self) -> np.ndarray:
        """The warm start of the next solve (36-D, wxyz): the last solution or the reset pose."""

    @abstractmethod
    def retarget(self, frame: KeypointFrame) -> RetargetResult:
        """Retarget one frame. Raises a :class:`RetargetError` subclass on bad input."""

    @abstractmethod
    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None) -> RetargetResult:
        """IK on robot-frame targets (K, 4, 4) in layout order (deployment).

        Warm-started from ``q_init`` (36-D), or from the last solution when None.
        """


# Imported on first use: ``import services.retarget`` stays light (no Pinocchio, no mink).
_RETARGETERS: Registry[Retargeter] = Registry(
    ("retargeter", "retargeters"), ("services.retarget.gmr", "services.retarget.skr")
)
#: Class decorator ``@register_retargeter(name, ConfigType)``: ``make_retargeter(config)``
#: builds it.
register_retargeter = _RETARGETERS.register
available_retargeters = _RETARGETERS.available
#: Build the retargeter of a config (SkrConfig, GmrConfig), passing ``kwargs`` on
#: (``kinematics``); ConfigError lists the valid ones.
make_retargeter = _RETARGETERS.make
