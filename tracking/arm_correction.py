"""Arm task-space correction: the arm joints that put the robot's TCPs where the reference's are.

TWIST2 tracks the reference in joint space, and its base drifts from the reference root;
both move the hands away from where the reference puts them in the world. Each tick
:class:`ArmCorrector` takes the reference's TCP poses in the world, T*_s = FK_s(q_ref)
(q_ref: the reference root pose and joints), and solves the 7 joints a_s of each arm
(shoulder pitch/roll/yaw, elbow, wrist roll/pitch/yaw) on the *measured* robot, q =
(measured base pose, measured leg and waist joints, a), by damped least squares from the
reference's arm joints (each tick afresh: a solution carried over from tick to tick
wanders):

    e_s = [p*_s − p_s(q),  w_rot · log3(R*_s R_s(q)ᵀ)]        (world frame; [m], [m])
    a_s ← clip(a_s + J_sᵀ (J_s J_sᵀ + λ² I)⁻¹ e_s,  lo, hi)       (``iterations`` times)

J_s the rows of the TCP's frame Jacobian (orientation rows scaled by w_rot) on that arm's
7 columns; lo, hi the joint limits narrowed to the reference's arm joints ±
``max_offset_rad`` (a far target bends the arm that far and no further). Where the robot
turns or leans away from the reference, the hands reach only within that box.

The solution replaces the tracker's q_des on those 14 joints, with ``kp_scale``/
``kd_scale`` times the tracker's arm gains, plus the static sag g_a(q)/kp_a (g the
generalized gravity of the solved configuration, Pinocchio), so that the PD torque
kp_a (q_des − q) holds the arm where it was solved: with TWIST2's gains (4 N m/rad at the
wrists) the hand otherwise sags by centimetres. The tracker is handed the solved arms as
its reference's (:meth:`ArmCorrector.reference`). The controller weighs the correction
down while the reference walks (``off_while_walking``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from common.bounds import NonNegative, Positive, check_bounds
from common.errors import ConfigError
from common.g1 import NUM_JOINTS, Keypoint, joint_index
from common.messages import RobotState
from tracking.reference import ReferenceTarget

__all__ = ["ARM_INDICES", "ArmCorrectionConfig", "ArmCorrector", "ArmPlan"]

_ARM_JOINTS = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_roll",
    "wrist_pitch",
    "wrist_yaw",
)
#: The 7 joints of each arm (left, right), indices into JOINT_NAMES (SDK order).
ARM_INDICES: tuple[tuple[int, ...], tuple[int, ...]] = (
    tuple(joint_index(f"left_{j}_joint") for j in _ARM_JOINTS),
    tuple(joint_index(f"right_{j}_joint") for j in _ARM_JOINTS),
)
_ARMS = np.array(ARM_INDICES[0] + ARM_INDICES[1])
_TCPS = (Keypoint.LEFT_TCP, Keypoint.RIGHT_TCP)


@dataclass(frozen=True)
class ArmCorrectionConfig:
    """Settings of the arm task-space correction (see :mod:`tracking.arm_correction`).

    Attributes:
        enabled: Apply the correction (off: the tracker's arm targets and gains).
        iterations: Damped-least-squares iterations per tick and arm.
        damping: λ of the damped least squares [m].
        rot_weight: w_rot, the weight of the orientation error against the position
            error [m/rad]: 0.03 counts 1 rad of TCP rotation like 3 cm of position, so
            the position is met first and the orientation as far as the arm then allows.
        gravity: Add the static sag of each arm joint, g(q)/kp (g the generalized gravity
            torque at the solution on the measured base), to its target.
        kp_scale: The arm joints' stiffness is this times the tracker's. The robot
            bridge's guard caps every gain at 2× TWIST2's by default; 2 is the stiffest
            arm it lets through, which halves what the hand lags behind a moving target
            and what an unmodelled load (a held object) sags it.
        kd_scale: The arm joints' damping is this times the tracker's.
        max_offset_rad: The solution stays within this of the reference's arm joints
            (per joint) [rad]: wide enough for the shoulders to make up a base that stands
            a few centimetres off, narrow enough that a target out of reach does not fold
            the arm.
        off_while_walking: Weigh the correction by 1 − g, g the controller's drift
            correction's speed gate (0 standing, 1 once the reference's root moves at
            ``gate_speed_m_s``): world-anchored hands on a walking robot swing against
            its sway and unbalance TWIST2.
        base_error_off_m: No correction once the base is this far from the reference
            root (horizontally) [m]: hands stretched toward a target the stance cannot
            reach pull the robot after them.
        base_error_fade_m: The correction fades out over this much base error before
            ``base_error_off_m`` [m].
    """

    enabled: bool = False
    iterations: Positive[int] = 5
    damping: Positive[float] = 0.02
    rot_weight: NonNegative[float] = 0.03
    gravity: bool = True
    kp_scale: Positive[float] = 2.0
    kd_scale: Positive[float] = 2.0
    max_offset_rad: NonNegative[float] = 1.5
    off_while_walking: bool = True
    base_error_off_m: NonNegative[float] = 0.3
    base_error_fade_m: Positive[float] = 0.1

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.iterations > 50:
            raise ConfigError(f"iterations must be at most 50, got {self.iterations}")


@dataclass(frozen=True)
class ArmPlan:
    """One tick's arm correction.

    Attributes:
        weight: w ∈ (0, 1], how far the arms are moved from the tracker's to the solution.
        arm_pos: The solution's 14 arm joints (``ARM_INDICES`` order, left then right) [rad].
        sag: The generalized gravity torque on the 14 arm joints at the solution [N m]
            (zeros without ``gravity``).
    """

    weight: float
    arm_pos: np.ndarray
    sag: np.ndarray


class ArmCorrector:
    """:mod:`tracking.arm_correction`'s solve, on a G1 model built once (Pinocchio).

    Attributes:
        skipped: Ticks without a correction because the state had no base pose.
        last_error_m: Largest TCP position error left by the last solve [m].
    """

    def __init__(self, cfg: ArmCorrectionConfig):
        from common.kinematics import NV, G1Kinematics

        self.cfg = cfg
        self.kin = G1Kinematics()
        self._fids = self.kin.frame_ids(_TCPS)
        self._pos = np.zeros((2, 3))
        self._rot = np.zeros((2, 3, 3))
        self._jac = np.zeros((12, NV))
        self._w = np.array([1.0] * 3 + [cfg.rot_weight] * 3)
        self._lam = cfg.damping**2 * np.eye(6)
        self._cols = [np.array(idx) + 6 for idx in ARM_INDICES]  # tangent columns
        self._qi = [np.array(idx) + 7 for idx in ARM_INDICES]  # configuration entries
        self._lower, self._upper = self.kin.lower, self.kin.upper
        self._gravity = np.zeros(NV)
        self.skipped = 0
        self.last_error_m = float("nan")

    def solve(self, state: RobotState, target: ReferenceTarget) -> np.ndarray | None:
        """The 29 joints with both arms solved (measured legs and waist), or None (no base
        pose in ``state``, as from a real robot: counted in ``skipped``). A RobotState holds
        only finite arrays (a non-finite one is refused when it is built)."""
        if state.base_pos_m is None or state.base_quat is None:
            self.skipped += 1
            return None
        kin, cfg = self.kin, self.cfg
        q_ref = kin.to_pin(kin.configuration(target.joint_pos, target.root_pos_m, target.root_quat))
        q_ref[3:7] /= np.linalg.norm(q_ref[3:7])
        kin.forward(q_ref, self._fids, self._pos, self._rot)
        p_t, r_t = self._pos.copy(), self._rot.copy()
        ref = np.asarray(target.joint_pos, dtype=float)
        lo = np.maximum(self._lower, ref - cfg.max_offset_rad)
        hi = np.minimum(self._upper, ref + cfg.max_offset_rad)
        joints = np.array(state.q, dtype=float)
        joints[_ARMS] = ref[_ARMS]
        q = kin.to_pin(kin.configuration(joints, state.base_pos_m, state.base_quat))
        q[3:7] /= np.linalg.norm(q[3:7])
        err = np.zeros(6)
        for _ in range(cfg.iterations):
            kin.linearize(q, self._fids, self._pos, self._rot, self._jac)
            for s in range(2):
                err[:3] = p_t[s] - self._pos[s]
                err[3:] = kin.log3(r_t[s] @ self._rot[s].T)
                jac = self._w[:, None] * self._jac[6 * s : 6 * s + 6, self._cols[s]]
                step = jac.T @ np.linalg.solve(jac @ jac.T + self._lam, self._w * err)
                qi = self._qi[s]
                q[qi] = np.clip(q[qi] + step, lo[qi - 7], hi[qi - 7])
        kin.forward(q, self._fids, self._pos, self._rot)
        if cfg.gravity:
            self._gravity = kin.gravity(q)
        self.last_error_m = float(np.linalg.norm(p_t - self._pos, axis=1).max())
        return np.asarray(q[7 : 7 + NUM_JOINTS], dtype=float)

    def plan(
        self, state: RobotState, target: ReferenceTarget, weight: float = 1.0
    ) -> ArmPlan | None:
        """This tick's correction, or None where there is none (weight 0, or no base pose).

        The weight w = clip(weight, 0, 1) · clip((base_error_off_m − e) / base_error_fade_m,
        0, 1), e the base's horizontal distance from the reference root [m], blends the
        arms from the tracker's (0) to the solution's (1); w = 0 solves nothing.
        """
        cfg = self.cfg
        w = float(np.clip(weight, 0.0, 1.0))
        if state.base_pos_m is not None:
            e = float(np.linalg.norm(np.asarray(target.root_pos_m[:2]) - state.base_pos_m[:2]))
            w *= float(np.clip((cfg.base_error_off_m - e) / cfg.base_error_fade_m, 0.0, 1.0))
        if w == 0.0:
            return None
        sol = self.solve(state, target)
        if sol is None:
            return None
        sag = self._gravity[_ARMS + 6] if cfg.gravity else np.zeros(len(_ARMS))
        return ArmPlan(w, sol[_ARMS], sag)

    @staticmethod
    def reference(target: ReferenceTarget, plan: ArmPlan) -> ReferenceTarget:
        """``target`` with its arms blended toward the solution, q_a + w (q*_a − q_a): the
        tracker then sees the arms it is made to hold as its reference's (TWIST2 observes
        its reference's joints beside the measured ones; arms held away from their
        reference turn it)."""
        joints = np.array(target.joint_pos, dtype=float)
        joints[_ARMS] += plan.weight * (plan.arm_pos - joints[_ARMS])
        return dataclasses.replace(target, joint_pos=joints)

    def apply(
        self, q_track: np.ndarray, kp: np.ndarray, kd: np.ndarray, plan: ArmPlan
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_des, kp, kd) with both arms blended from the tracker's toward the solution with
        its static sag, q_a ← q_a + w (q*_a + g_a / kp'_a − q_a), and kp'_a = kp_a (1 + w
        (kp_scale − 1)), likewise kd_a."""
        cfg = self.cfg
        q_out, kp_out, kd_out = np.array(q_track, float), np.array(kp, float), np.array(kd, float)
        kp_out[_ARMS] *= 1.0 + plan.weight * (cfg.kp_scale - 1.0)
        kd_out[_ARMS] *= 1.0 + plan.weight * (cfg.kd_scale - 1.0)
        goal = plan.arm_pos + plan.sag / np.maximum(kp_out[_ARMS], 1e-6)
        q_out[_ARMS] += plan.weight * (goal - q_out[_ARMS])
        return q_out, kp_out, kd_out
