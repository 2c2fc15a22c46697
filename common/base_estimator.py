"""Pelvis position and velocity without ground truth: stance-foot leg odometry with the IMU.

A real G1 reports joints and its pelvis IMU, not where its pelvis is. This estimator
supplies ``base_pos_m``, ``base_quat`` and ``base_lin_vel`` of a
:class:`~common.messages.RobotState` from those alone, as legged-robot state estimators
do (kinematic odometry through the stance foot), on flat ground at z = 0.

Per update, with R the pelvis orientation from the IMU quaternion (world from pelvis)
and FK the G1's forward kinematics with the pelvis at the origin (Pinocchio,
:class:`~common.kinematics.G1Kinematics`), the soles' contact points relative to the
pelvis in world axes are

    s_j = R · FK_foot(j)(q) · c_j − ρ ẑ,    j = 0..7

c_j the end points of the soles' outer collision capsules (heel and toe, each side, each
foot: :data:`SOLE_POINTS_M`), ρ their radius: s_j is the lowest point of capsule end j.

- **Height**: the lowest of them touches the floor, so p_z = −min_j s_j,z.
- **Contact** σ: the lowest point, argmin_j s_j,z, carries the pelvis; the stance foot
  is σ's foot. A point rather than the foot's frame: a foot rolling onto its toe or heel
  pivots about that point, which stays put while the frame moves. Points that touch the
  floor together (a flat foot, double support) may take turns at no cost.
- **Horizontal position**: the contact point stays where it touched down (anchor a,
  2-D): p_xy = a − s_σ,xy. When σ changes, the new point's anchor is taken where the
  current estimate puts it, a ← a − s_σ,xy + s_σ',xy (both at this update), so the
  estimate is continuous; it drifts by what the feet slip and by FK errors.
- **Velocity**: the position differenced and low-pass filtered (time constant τ),
  v_k = v_{k−1} + α ((p_k − p_{k−1}) / Δt − v_{k−1}), α = Δt / (τ + Δt); the vertical
  component likewise.
- **Orientation**: ``base_quat`` is the IMU quaternion (the G1's IMU is aligned with the
  pelvis); its yaw drifts as the IMU's does.

The estimate's horizontal origin is ``init_xy_m`` at the first update (where the robot
starts); the height is absolute above the floor. It assumes at least one foot on flat
ground: lifted off the floor (a gantry) the height reads the feet's depth below the pelvis.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from common.errors import NonFiniteError
from common.g1 import NUM_JOINTS, Keypoint
from common.geometry import mat_from_quat
from common.kinematics import G1Kinematics
from common.messages import RobotState

__all__ = ["SOLE_POINTS_M", "SOLE_RADIUS_M", "BaseEstimate", "BaseEstimator", "EstimatorConfig"]

#: End points of the sole's outer collision capsules in the foot keypoint's frame
#: (``left_foot``/``right_foot`` site, axes of the ankle roll link) [m]: heel and toe, each
#: side (mjlab's ``*_foot2``/``*_foot6_collision``, 0.0835 m half-length about x = 0.0395,
#: y = ±0.018, z = −0.025 in the link; the site is at (0.04, 0, −0.037)).
SOLE_POINTS_M = np.array(
    [
        [x - 0.04, y, -0.025 + 0.037]
        for x in (0.0395 - 0.0835, 0.0395 + 0.0835)
        for y in (-0.018, 0.018)
    ]
)
SOLE_RADIUS_M = 0.01  #: radius of those capsules [m]

_FEET = (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT)


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`BaseEstimator`.

    Attributes:
        velocity_tau_s: Time constant of the velocity's low-pass filter [s].
        init_xy_m: Horizontal pelvis position at the first update [m] (the estimate's origin).
    """

    velocity_tau_s: float = 0.02
    init_xy_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class BaseEstimate:
    """One estimate: pelvis position [m], orientation (w, x, y, z), linear velocity [m/s]
    (world frame) and the contact point σ (index into :meth:`BaseEstimator.soles`)."""

    pos_m: np.ndarray
    quat: np.ndarray
    lin_vel: np.ndarray
    contact: int


class BaseEstimator:
    """Contact-point leg odometry (module docstring); one instance per robot, fed in time order.

    Args:
        cfg: Settings.
        kinematics: The G1's forward kinematics (built from the cached MJCF by default).

    Attributes:
        rejected: Updates refused for non-finite joints or IMU quaternion.
    """

    def __init__(self, cfg: EstimatorConfig | None = None, kinematics: G1Kinematics | None = None):
        self.cfg = cfg or EstimatorConfig()
        self.kin = kinematics or G1Kinematics()
        self.rejected = 0
        self.reset()

    def reset(self) -> None:
        """Forget the anchor and the velocity: the next update starts at ``init_xy_m``."""
        self._t_s = -np.inf
        self._anchor = np.zeros(2)
        self._last: BaseEstimate | None = None

    def soles(self, q: np.ndarray, imu_quat: np.ndarray) -> np.ndarray:
        """Contact points s_j (8, 3) [m] of the soles relative to the pelvis in world axes:
        left foot's first (:data:`SOLE_POINTS_M` order), then the right's."""
        rot = mat_from_quat(imu_quat)
        cfg = np.concatenate([np.zeros(3), [1.0, 0.0, 0.0, 0.0], q])
        poses = self.kin.keypoint_poses(cfg, _FEET)  # in the pelvis frame
        pts = np.einsum("kab,jb->kja", poses[:, :3, :3], SOLE_POINTS_M) + poses[:, None, :3, 3]
        out = pts.reshape(-1, 3) @ rot.T
        out[:, 2] -= SOLE_RADIUS_M
        return out

    def update(self, q: np.ndarray, imu_quat: np.ndarray, t_s: float) -> BaseEstimate:
        """The estimate at time ``t_s`` [s] from joints ``q`` (29, SDK order) [rad] and the
        IMU quaternion (w, x, y, z). A ``t_s`` not after the previous update's returns the
        previous estimate.

        Raises:
            NonFiniteError: ``q`` or ``imu_quat`` holds NaN/inf or has the wrong shape
                (counted in ``rejected``); the estimator is left as it was.
        """
        q = np.asarray(q, dtype=float)
        quat = np.asarray(imu_quat, dtype=float)
        if (
            q.shape != (NUM_JOINTS,)
            or quat.shape != (4,)
            or not (np.all(np.isfinite(q)) and np.all(np.isfinite(quat)))
            or np.linalg.norm(quat) < 0.5
        ):
            self.rejected += 1
            raise NonFiniteError(
                f"base estimator: joints {q.shape} and IMU quaternion {quat.shape} must be finite"
                f" ({NUM_JOINTS},) and (4,), the quaternion a rotation"
            )
        if self._last is not None and t_s <= self._t_s:
            return self._last
        quat = quat / np.linalg.norm(quat)
        pts = self.soles(q, quat)
        contact = int(np.argmin(pts[:, 2]))
        last = self._last
        if last is None:
            self._anchor = np.asarray(self.cfg.init_xy_m, dtype=float) + pts[contact, :2]
        elif contact != last.contact:
            self._anchor += pts[contact, :2] - pts[last.contact, :2]
        pos = np.array([*(self._anchor - pts[contact, :2]), -pts[contact, 2]])
        vel = np.zeros(3)
        if last is not None:
            dt = t_s - self._t_s
            alpha = dt / (self.cfg.velocity_tau_s + dt)
            vel = last.lin_vel + alpha * ((pos - last.pos_m) / dt - last.lin_vel)
        self._t_s = t_s
        self._last = BaseEstimate(pos, quat, vel, contact)
        return self._last

    def fill(self, state: RobotState, t_s: float) -> RobotState:
        """``state`` with its ``base_*`` fields replaced by the estimate at ``t_s`` [s]
        (a RobotState's joints and IMU quaternion are finite by construction)."""
        est = self.update(state.q, state.imu_quat, t_s)
        return dataclasses.replace(
            state,
            base_pos_m=est.pos_m.copy(),
            base_quat=est.quat.copy(),
            base_lin_vel=est.lin_vel.copy(),
        )
