"""Spatial Keypoint Retargeting (SKR), paper section "Bridge: Keypoint Retargeting System".

One frame of human keypoints (K5 or K7, eq. keypoint_layout) becomes a 36-D G1 reference:

1. **Robot frame.** Each human pose is mapped into the robot world by the fixed
   calibration ``world_from_human`` (tracking frame → z-up robot world).
2. **Leg scaling** (eq. leg_scaling). With d_i = p_i − p_pelvis, the z component of d_i is
   multiplied by λ_leg for foot and knee keypoints; nothing else changes (x, y of every
   displacement, every orientation, the TCPs and the pelvis itself are untouched). The
   paper calls this pelvis-local and vertical; we scale along the *gravity-aligned* pelvis
   frame (the pelvis heading frame, z = world up), which is the paper's "pelvis-relative
   vertical displacement" and stays vertical when the operator leans or tilts the hips.
3. **Calibrated offsets.** A fixed pose offset per keypoint, T_robot = T_adjusted · T_offset,
   accounts for where the tracker sits relative to the robot frame.
4. **Alignment on the initial pelvis** (paper: "aligns the demonstration according to the
   initial pelvis position"). On the first frame after :meth:`SkrRetargeter.reset`, a
   rigid motion of the horizontal plane is fixed and kept for the whole demonstration:
   a rotation about the vertical through the human pelvis by ψ_0 = ψ_robot − ψ_human
   (``align_yaw``; ψ the pelvis heading, atan2(R₁₀, R₀₀)), then the translation that
   puts the human pelvis on the robot's pelvis (x, y) (``align_xy``), both of the reset
   configuration: p ↦ Rz(ψ_0) (p − c) + c', R ↦ Rz(ψ_0) R with c the first human pelvis
   and c' the robot's. The demonstration then starts where and as the robot stands,
   whichever way the operator faced.
   **Height** (``height_mode``): the human floor is not observed and a human pelvis is
   ~1/λ_leg times higher than the robot's, so the vertical offset is what makes the feet
   land on the floor. ``"floor"`` (default): every frame, all keypoints are shifted
   vertically so that the lower of the two adjusted foot targets sits at ``floor_z_m``
   (the foot keypoint is the sole site of the MJCF); pelvis–TCP and pelvis–foot geometry
   are preserved exactly, a crouch lowers the robot pelvis by the scaled amount, and a
   foot lifted by the operator is lifted on the robot by the same height above the other
   foot. ``"initial"``: the same shift is computed on the first frame only and then
   kept (a human jump would then lift the robot). ``"none"``: no vertical shift
   (targets already robot-native, e.g. in tests). With ``tcp_world_height`` the shift
   leaves the TCPs at their world height: in a task world shared by demonstrator and
   robot the objects sit at world heights, and the pelvis-preserving shift would put a
   grasp (1 − λ_leg) × the leg length (~0.27 m for a 0.95 m pelvis) under its object.
5. **Weighted IK** (eq. skr_ik): min Σ w_i ‖e_i(q)‖² + λ_q ‖q − q_{t−1}‖² subject to the
   joint limits, warm-started from q_{t−1}, solved by damped Gauss–Newton steps whose
   box-constrained normal equations are solved with LAPACK ``dposv`` and an active set on
   the violated bounds. Two stages: 1) foot support (foot position and orientation) and
   pelvis orientation; 2) pelvis position, TCP positions and orientations (orientation
   weighted lower), knees in K7, with the stage-1 tasks kept.
   Iterations are capped per stage; every solve reports residuals and convergence.

Deployment (eq. rel_decode): the policy's relative keypoints are decoded against the
forward kinematics of the reference the robot tracks into robot-frame targets;
:meth:`SkrRetargeter.solve` takes such targets directly (steps 1–4 do not apply) and
:func:`targets_from_pelvis_frame` turns pelvis-frame targets into world targets.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dposv  # pyright: ignore[reportAttributeAccessIssue]

from common.errors import ConfigError
from common.g1 import POS_LOWER, POS_UPPER, Keypoint, layout
from common.geometry import mat_from_quat
from common.kinematics import NV, G1Kinematics
from common.messages import KeypointFrame
from services.retarget.base import (
    InvalidKeypointError,
    MissingKeypointError,
    Retargeter,
    RetargetResult,
    UnreachableKeypointError,
    register_retargeter,
    validate_keypoints,
)

__all__ = [
    "KeypointOffset",
    "SkrConfig",
    "SkrRetargeter",
    "TWIST2_STANDING_KNEE_RAD",
    "calibrated_leg_scale",
    "human_from_robot_poses",
    "targets_from_pelvis_frame",
]

_P, _LF, _RF, _LT, _RT, _LK, _RK = (
    Keypoint.PELVIS,
    Keypoint.LEFT_FOOT,
    Keypoint.RIGHT_FOOT,
    Keypoint.LEFT_TCP,
    Keypoint.RIGHT_TCP,
    Keypoint.LEFT_KNEE,
    Keypoint.RIGHT_KNEE,
)
_LEG = (_LF, _RF, _LK, _RK)
_HEIGHT_MODES = ("floor", "initial", "none")


def _quat_tensor() -> np.ndarray:
    """T (16, 9) with R(q).ravel() = (q qᵀ).ravel() @ T / |q|² for q = (w, x, y, z) (homogeneous
    form)."""
    t = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)
    for (a, b), (i, j), c in (
        ((w, w), (0, 0), 1),
        ((x, x), (0, 0), 1),
        ((y, y), (0, 0), -1),
        ((z, z), (0, 0), -1),
        ((w, w), (1, 1), 1),
        ((x, x), (1, 1), -1),
        ((y, y), (1, 1), 1),
        ((z, z), (1, 1), -1),
        ((w, w), (2, 2), 1),
        ((x, x), (2, 2), -1),
        ((y, y), (2, 2), -1),
        ((z, z), (2, 2), 1),
        ((x, y), (0, 1), 2),
        ((w, z), (0, 1), -2),
        ((x, z), (0, 2), 2),
        ((w, y), (0, 2), 2),
        ((x, y), (1, 0), 2),
        ((w, z), (1, 0), 2),
        ((y, z), (1, 2), 2),
        ((w, x), (1, 2), -2),
        ((x, z), (2, 0), 2),
        ((w, y), (2, 0), -2),
        ((y, z), (2, 1), 2),
        ((w, x), (2, 1), 2),
    ):
        t[a, b, i, j] += c
    return t.reshape(16, 9)


_QUAT_T = _quat_tensor()


@dataclass(frozen=True)
class KeypointOffset:
    """Fixed calibrated pose of the robot keypoint frame in the (adjusted) human keypoint frame.

    Attributes:
        pos_m: Translation [m] in the human keypoint frame.
        quat_wxyz: Rotation (w, x, y, z).
    """

    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


def _stage1() -> dict[Keypoint, tuple[float, float]]:
    return {_LF: (100.0, 10.0), _RF: (100.0, 10.0), _P: (10.0, 1.0)}


def _stage2() -> dict[Keypoint, tuple[float, float]]:
    return {
        _LF: (100.0, 10.0),
        _RF: (100.0, 10.0),
        _P: (100.0, 1.0),
        _LT: (30.0, 1.0),
        _RT: (30.0, 1.0),
        _LK: (5.0, 0.0),
        _RK: (5.0, 0.0),
    }


@dataclass(frozen=True)
class SkrConfig:
    """SKR settings. Weights multiply squared errors in [m²] (position) and [rad²] (rotation).

    Attributes:
        num_keypoints: 5 (K5) or 7 (K7).
        leg_scale: λ_leg of eq. leg_scaling, applied to the pelvis→foot/knee z only.
        stage1: (position, rotation) weight per keypoint, stage 1 (foot support, orientation).
        stage2: (position, rotation) weight per keypoint, stage 2 (pelvis, TCPs, knees);
            keypoints outside the layout are ignored (knees in K5).
        reg_weight: λ_q of eq. skr_ik, pull towards the previous solution [1/rad²].
        damping: Levenberg–Marquardt damping of each Gauss–Newton step; vanishes at convergence.
            Keep it below ``reg_weight``: in the null space of the tasks the return towards
            the regularized optimum contracts by damping / (damping + reg_weight) per step.
        posture_weight: Weak pull of the (waist, arm) joints towards the nominal standing
            pose [1/rad²]. Not in eq. skr_ik: the K5 tasks leave 5 upper-body DoFs free
            (waist 3, arm swivel 2) and λ_q alone lets them drift over a long demonstration
            into the joint limits; this prior pins the null space (its cost in keypoint
            accuracy: ``benchmarks/skr_accuracy.py``).
        offsets: Calibrated offset per keypoint (identity where absent).
        world_from_human_pos_m: Translation of the human tracking frame in the robot world [m].
        world_from_human_quat_wxyz: Rotation of the human tracking frame in the robot world.
        align_xy: Align the first frame's pelvis (x, y) on the reset configuration's pelvis.
        align_yaw: Rotate the demonstration about the vertical so that the first frame's
            pelvis heading is the reset configuration's.
        height_mode: "floor", "initial" or "none" (module docstring).
        floor_z_m: Height of the floor for the foot keypoints [m].
        max_iters: Gauss–Newton iteration cap per stage.
        step_tol: A stage stops when the largest step component is below this [rad or m].
        pos_tol_m: A stage also stops, before stepping, when every weighted position error
            is below this and every weighted rotation error below ``rot_tol_rad`` (per
            component) [m].
        rot_tol_rad: The rotation bound of that stop [rad].
        max_step: Largest step component per iteration [rad or m] (trust region).
        max_reach_m: A target farther than this from the pelvis target is rejected [m].
        accept_pos_m: A result whose largest position residual exceeds this is not ok [m].
        accept_rot_rad: A result whose largest rotation residual exceeds this is not ok [rad];
            only keypoints whose rotation the last stage weights count (not the knees').
        quat_norm_tol: Allowed deviation of an input quaternion's norm from 1.
        tcp_world_height: The vertical shift of ``height_mode`` moves every keypoint but
            the TCPs (module docstring, step 4).
    """

    num_keypoints: int = 5
    leg_scale: float = 0.75
    stage1: Mapping[Keypoint, tuple[float, float]] = field(default_factory=_stage1)
    stage2: Mapping[Keypoint, tuple[float, float]] = field(default_factory=_stage2)
    reg_weight: float = 1e-4
    damping: float = 1e-5
    posture_weight: tuple[float, float] = (1e-4, 1e-6)
    offsets: Mapping[Keypoint, KeypointOffset] = field(default_factory=dict)
    world_from_human_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    world_from_human_quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    align_xy: bool = True
    align_yaw: bool = True
    height_mode: str = "floor"
    floor_z_m: float = 0.0
    max_iters: tuple[int, int] = (2, 10)
    step_tol: float = 1e-4
    pos_tol_m: float = 5e-4
    rot_tol_rad: float = 5e-3
    max_step: float = 0.4
    max_reach_m: float = 1.5
    accept_pos_m: float = 0.05
    accept_rot_rad: float = 0.35
    quat_norm_tol: float = 1e-2
    tcp_world_height: bool = False

    def __post_init__(self) -> None:
        layout(self.num_keypoints)  # raises FrameError listing the valid layouts
        if not 0.0 < self.leg_scale <= 2.0:
            raise ConfigError(f"leg_scale must be in (0, 2], got {self.leg_scale}")
        if self.height_mode not in _HEIGHT_MODES:
            raise ConfigError(
                f"unknown height_mode {self.height_mode!r}; valid: {', '.join(_HEIGHT_MODES)}"
            )
        if len(self.max_iters) != 2 or min(self.max_iters) < 1:
            raise ConfigError(
                f"max_iters must be two positive caps (stage 1, stage 2), got {self.max_iters}"
            )
        if self.reg_weight < 0 or self.damping < 0 or self.reg_weight + self.damping <= 0:
            raise ConfigError("reg_weight and damping must be >= 0 and not both 0")


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Stage:
    """Preallocated buffers of one IK stage: its frames, row weights, tolerances and targets."""

    def __init__(
        self,
        kin: G1Kinematics,
        kps: tuple[Keypoint, ...],
        weights: Mapping[Keypoint, tuple[float, float]],
        max_iters: int,
        pos_tol: float,
        rot_tol: float,
    ):
        used = [i for i, kp in enumerate(kps) if kp in weights and max(weights[kp]) > 0]
        self.index = np.array(used, dtype=int)  # into the layout
        self.covers_layout = len(used) == len(kps)
        self.fids = kin.frame_ids([kps[i] for i in used])
        n = len(used)
        sw = np.zeros((n, 6))
        tol = np.full((n, 6), np.inf)
        for j, i in enumerate(used):
            wp, wr = weights[kps[i]]
            sw[j, :3] = np.sqrt(wp)
            sw[j, 3:] = np.sqrt(wr)
            if wp > 0:
                tol[j, :3] = pos_tol
            if wr > 0:
                tol[j, 3:] = rot_tol
        self.sw = sw.reshape(-1)
        self.sw_col = self.sw[:, None].copy()
        self.tol = tol.reshape(-1)
        self.rot_rows = [j for j, i in enumerate(used) if weights[kps[i]][1] > 0]
        self.pos = np.zeros((n, 3))
        self.rot = np.zeros((n, 3, 3))
        self.jac = np.zeros((6 * n, NV))
        self.wjac = np.zeros((6 * n, NV))
        self.err = np.zeros(6 * n)
        self.werr = np.zeros(6 * n)
        self.err6 = self.err.reshape(n, 6)
        self.target_p = np.zeros((n, 3))
        self.target_r = np.zeros((n, 3, 3))
        self.max_iters = max_iters


def _box_solve(h: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Minimize ½ xᵀHx − gᵀx with lo ≤ x[6:] ≤ hi (root unbounded); H symmetric positive definite.

    Solves the unconstrained system, then fixes violated joint bounds and re-solves the free
    part (a primal active set that only grows, at most a few rounds, then a final clip).
    """
    x = dposv(h.T, g)[1]
    xj = x[6:]
    viol = (xj < lo) | (xj > hi)
    if not viol.any():
        return x
    fixed = np.zeros(lo.shape[0] + 6, dtype=bool)
    bound = np.zeros_like(x)
    for _ in range(4):
        vj = np.flatnonzero(viol) + 6
        fixed[vj] = True
        bound[vj] = np.where(x[vj] < lo[vj - 6], lo[vj - 6], hi[vj - 6])
        free = np.flatnonzero(~fixed)
        fx = np.flatnonzero(fixed)
        rhs = g[free] - h[np.ix_(free, fx)] @ bound[fx]
        x = bound.copy()
        x[free] = dposv(h[np.ix_(free, free)].T, rhs)[1]
        xj = x[6:]
        viol = ((xj < lo - 1e-12) | (xj > hi + 1e-12)) & ~fixed[6:]
        if not viol.any():
            return x
    x[6:] = np.clip(x[6:], lo, hi)
    return x


def targets_from_pelvis_frame(
    kin: G1Kinematics, q_current: np.ndarray, targets_pel: np.ndarray
) -> np.ndarray:
    """World targets (K, 4, 4) from targets expressed in the current pelvis frame (eq. rel_decode).

    Args:
        kin: The kinematics whose FK gives the current pelvis pose.
        q_current: (36,) the robot's current configuration (wxyz).
        targets_pel: (K, 4, 4) decoded keypoint targets T̂^pel in the current pelvis frame.
    """
    pelvis = kin.keypoint_poses(q_current, (_P,))[0]
    return pelvis @ np.asarray(targets_pel, dtype=float)


#: The knee bend [rad] the G1 stands with under TWIST2 (0.41–0.43 measured in the MuJoCo
#: G1), which :func:`calibrated_leg_scale` gives the operator's standing by default.
TWIST2_STANDING_KNEE_RAD = 0.42


def calibrated_leg_scale(
    standing: KeypointFrame,
    kin: G1Kinematics | None = None,
    knee_rad: float = TWIST2_STANDING_KNEE_RAD,
) -> float:
    """λ_leg of eq. leg_scaling calibrated to one operator: the pelvis height of the G1
    standing with its knees bent ``knee_rad`` over the operator's standing pelvis-to-foot
    height,

        λ_leg = z_pelvis,G1(knee_rad) / (z_pelvis − min(z_left_foot, z_right_foot)),

    with ``standing`` a frame of the operator standing upright (the paper's 0.75 is such a
    ratio for its demonstrator) and z_pelvis,G1 the pelvis height of
    :meth:`~common.kinematics.G1Kinematics.standing_configuration` [m]. The default bend is
    the one TWIST2 stands with: handed a standing reference bent deeper, TWIST2 does not
    bend its knees to it but walks, forward while standing and back under a reach (the
    pelvis height differs by centimetres, the knee angle by tenths of a radian). Some bend
    leaves the legs the slack to make the operator's steps (horizontal displacements are
    not scaled); with 0.3 rad they are nearly straight and a 0.25 m step is out of reach.
    """
    kps = layout(len(standing.pos_m))
    z = np.asarray(standing.pos_m, dtype=float)[:, 2]
    height = z[kps.index(_P)] - min(z[kps.index(_LF)], z[kps.index(_RF)])
    if not height > 0:
        raise InvalidKeypointError(f"the standing frame's pelvis is {height:.3f} m above its feet")
    return float((kin or G1Kinematics()).standing_configuration(knee_rad)[2] / height)


def human_from_robot_poses(
    poses: np.ndarray, leg_scale: float = 0.75, floor_z_m: float = 0.0, stamp_ns: int = 0
) -> KeypointFrame:
    """A synthetic human frame whose SKR targets are ``poses``: the inverse of eq. leg_scaling.

    The z of each pelvis→foot/knee displacement is divided by λ_leg (the human's legs are
    longer), then the frame is shifted vertically so that the lower foot is at
    ``floor_z_m``, as a tracked human would stand. Used by the simulated demonstrator,
    the tests and the benchmarks.

    Args:
        poses: (K, 4, 4) robot keypoint poses in layout order (K5 or K7).
    """
    poses = np.array(poses, dtype=float)
    kps = layout(poses.shape[0])
    leg = np.array([kp in _LEG for kp in kps])
    pos = poses[:, :3, 3]
    pelvis_z = pos[kps.index(_P), 2]
    pos[leg, 2] = pelvis_z + (pos[leg, 2] - pelvis_z) / leg_scale
    pos[:, 2] += floor_z_m - pos[[kps.index(_LF), kps.index(_RF)], 2].min()
    return KeypointFrame.from_poses(poses, stamp_ns=stamp_ns)


@register_retargeter("skr", SkrConfig)
class SkrRetargeter(Retargeter):
    """Spatial Keypoint Retargeting with warm start (module docstring).

    Args:
        config: The settings; defaults to :class:`SkrConfig` ().
        kinematics: A shared :class:`G1Kinematics` (built once when None).
    """

    def __init__(self, config: SkrConfig | None = None, kinematics: G1Kinematics | None = None):
        self.cfg = cfg = config or SkrConfig()
        self.kin = kin = kinematics or G1Kinematics()
        self.keypoints = layout(cfg.num_keypoints)
        k = len(self.keypoints)
        self._fids = kin.frame_ids(self.keypoints)
        self._stages = tuple(
            _Stage(kin, self.keypoints, w, n, cfg.pos_tol_m, cfg.rot_tol_rad)
            for w, n in ((cfg.stage1, cfg.max_iters[0]), (cfg.stage2, cfg.max_iters[1]))
        )
        self._lam = cfg.reg_weight
        # Constant part of the normal matrix: λ_q + damping on every DoF, + posture on the upper
        # body.
        diag = np.full(NV, cfg.reg_weight + cfg.damping)
        posture = np.zeros(NV)
        posture[18:21] = cfg.posture_weight[0]
        posture[21:] = cfg.posture_weight[1]
        self._diag = np.diag(diag + posture)
        self._posture = posture[18:] if posture.any() else None
        self._pos = np.zeros((k, 3))
        self._rot = np.zeros((k, 3, 3))
        self._leg_mask = np.array([kp in _LEG for kp in self.keypoints])
        self._foot_idx = np.array([self.keypoints.index(_LF), self.keypoints.index(_RF)])
        self._pelvis_idx = self.keypoints.index(_P)
        last = cfg.stage2
        self._rot_checked = np.array([last.get(kp, (0.0, 0.0))[1] > 0 for kp in self.keypoints])
        self._tcp_mask = np.array(
            [kp in (Keypoint.LEFT_TCP, Keypoint.RIGHT_TCP) for kp in self.keypoints]
        )
        self._world_rot = mat_from_quat(np.asarray(cfg.world_from_human_quat_wxyz, float))
        self._world_pos = np.asarray(cfg.world_from_human_pos_m, float)
        off = [cfg.offsets.get(kp, KeypointOffset()) for kp in self.keypoints]
        self._off_pos = np.array([o.pos_m for o in off], dtype=float)
        self._off_rot = mat_from_quat(np.array([o.quat_wxyz for o in off], dtype=float))
        self._has_offsets = bool(cfg.offsets)
        self._has_world = not (
            np.allclose(self._world_rot, np.eye(3)) and not self._world_pos.any()
        )
        self._nominal = kin.standing_configuration()
        self._nominal_upper = self._nominal[7 + 12 :].copy()
        self._posture_grad = np.zeros(NV - 18)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, q: np.ndarray | None = None) -> None:
        """Start a new demonstration: re-arm the alignment, warm-start from ``q`` or the nominal
        pose."""
        q = self._nominal if q is None else np.asarray(q, dtype=float)
        q_pin = self.kin.to_pin(q)
        if not np.all(np.isfinite(q_pin)):
            raise InvalidKeypointError("reset configuration holds NaN/inf")
        q_pin[3:7] /= np.linalg.norm(q_pin[3:7])
        q_pin[7:] = np.clip(q_pin[7:], POS_LOWER, POS_UPPER)
        self._q = q_pin
        self._align: np.ndarray | None = None  # world translation fixed on the first frame
        self._align_rot: np.ndarray | None = (
            None  # Rz(ψ_0) fixed on the first frame (None: identity)
        )
        self._start_xy = q_pin[:2].copy()
        r = mat_from_quat(q_pin[[6, 3, 4, 5]])  # xyzw → wxyz
        self._start_yaw = float(np.arctan2(r[1, 0], r[0, 0]))

    @property
    def q(self) -> np.ndarray:
        """The last solution (36-D, wxyz): the warm start of the next solve."""
        return self.kin.from_pin(self._q)

    # ------------------------------------------------------------------ human → robot targets
    def validate(self, frame: KeypointFrame) -> None:
        """Raise a typed :class:`RetargetError` if the frame cannot be retargeted."""
        validate_keypoints(frame, self.keypoints, self.cfg.quat_norm_tol)

    def adjust(self, frame: KeypointFrame) -> np.ndarray:
        """Robot-frame targets (K, 4, 4) of a human frame: steps 1–4 of the module docstring.

        Stateful: the first frame after :meth:`reset` fixes the alignment. Raises the typed
        errors of :meth:`validate`, and :class:`UnreachableKeypointError` for a target
        farther than ``max_reach_m`` from the pelvis.
        """
        cfg = self.cfg
        k = len(self.keypoints)
        pos = np.array(frame.pos_m, dtype=float)
        quat = np.asarray(frame.quat, dtype=float)
        # Fast path of validate(): the full check (and its message) runs only if something is off.
        if (
            pos.shape != (k, 3)
            or quat.shape != (k, 4)
            or frame.valid is not None
            and not np.all(frame.valid)
        ):
            self.validate(frame)
        qq = (quat[:, :, None] * quat[:, None, :]).reshape(k, 16)
        n2 = qq[:, 0] + qq[:, 5] + qq[:, 10] + qq[:, 15]
        if not (
            np.isfinite(pos).all()
            and np.isfinite(n2).all()
            and (np.abs(np.sqrt(n2) - 1.0) <= cfg.quat_norm_tol).all()
        ):
            self.validate(frame)
        rot = (qq @ _QUAT_T).reshape(k, 3, 3) / n2[:, None, None]
        if self._has_world:
            rot = self._world_rot @ rot
            pos = pos @ self._world_rot.T + self._world_pos
        # eq. leg_scaling: z of the pelvis→leg-keypoint displacement (gravity-aligned pelvis frame).
        pelvis = pos[self._pelvis_idx]
        leg = self._leg_mask
        pos[leg, 2] = pelvis[2] + cfg.leg_scale * (pos[leg, 2] - pelvis[2])
        if self._has_offsets:
            pos = pos + np.einsum("kij,kj->ki", rot, self._off_pos)
            rot = rot @ self._off_rot
        human_xy = pelvis[:2].copy()  # what the alignment puts on the robot's pelvis
        if self._align is None and cfg.align_yaw:
            r = rot[self._pelvis_idx]
            self._align_rot = _rot_z(self._start_yaw - float(np.arctan2(r[1, 0], r[0, 0])))
        if self._align_rot is not None:  # about the world origin; the shift below recentres it
            pos = pos @ self._align_rot.T
            rot = self._align_rot @ rot
        if self._align is None or cfg.height_mode == "floor":
            shift = np.zeros(3)
            if self._align is not None:
                shift[:2] = self._align[:2]
            else:
                turned_xy = (
                    human_xy if self._align_rot is None else self._align_rot[:2, :2] @ human_xy
                )
                shift[:2] = (self._start_xy if cfg.align_xy else human_xy) - turned_xy
            if cfg.height_mode != "none":
                shift[2] = cfg.floor_z_m - pos[self._foot_idx, 2].min()
            self._align = shift
        pos += self._align
        if cfg.tcp_world_height:
            pos[self._tcp_mask, 2] -= self._align[2]
        self._check_reach(pos)
        out = np.empty((k, 4, 4))
        out[:, :3, :3] = rot
        out[:, :3, 3] = pos
        out[:, 3] = (0.0, 0.0, 0.0, 1.0)
        return out

    def _check_reach(self, pos: np.ndarray) -> None:
        d = pos - pos[self._pelvis_idx]
        far = np.einsum("ki,ki->k", d, d) > self.cfg.max_reach_m**2
        if far.any():
            names = [kp.value for kp, f in zip(self.keypoints, far, strict=True) if f]
            raise UnreachableKeypointError(
                f"targets farther than max_reach_m={self.cfg.max_reach_m} m from the pelvis:"
                f" {', '.join(names)}"
            )

    def retarget(self, frame: KeypointFrame) -> RetargetResult:
        """Human keypoints → reference: adjust, then IK warm-started from the last solution."""
        t0 = time.perf_counter()
        targets = self.adjust(frame)
        return self._solve(targets, t0)

    # ------------------------------------------------------------------ IK
    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None) -> RetargetResult:
        """IK on robot-frame targets (K, 4, 4) in layout order (deployment, tests).

        Args:
            targets: World poses of the layout's keypoints.
            q_init: Warm start (36-D); the last solution when None.
        """
        t0 = time.perf_counter()
        targets = np.asarray(targets, dtype=float)
        k = len(self.keypoints)
        if targets.shape != (k, 4, 4):
            raise MissingKeypointError(
                f"layout K{k} needs targets ({k}, 4, 4), got {targets.shape}"
            )
        if not np.isfinite(targets).all():
            raise InvalidKeypointError("targets hold NaN/inf")
        self._check_reach(targets[:, :3, 3])
        if q_init is not None:
            self.reset(q_init)
        return self._solve(targets, t0)

    def _solve(self, targets: np.ndarray, t0: float) -> RetargetResult:
        kin = self.kin
        q_prev = self._q
        q = q_prev.copy()
        iters = []
        converged = True
        lam, diag, step_tol, max_step = self._lam, self._diag, self.cfg.step_tol, self.cfg.max_step
        posture, pgrad, nominal = self._posture, self._posture_grad, self._nominal_upper
        log3, linearize, integrate, difference = (
            kin.log3,
            kin.linearize,
            kin.integrate,
            kin.difference,
        )
        dot, multiply = np.dot, np.multiply
        fresh = False  # the last stage's pos/rot buffers are at the final q
        first = self._stages[0]
        lower, upper = POS_LOWER, POS_UPPER
        for st in self._stages:
            st.target_p[:] = targets[st.index, :3, 3]
            st.target_r[:] = targets[st.index, :3, :3]
            err6, err = st.err6, st.err
            done = False
            it = 0
            while True:
                linearize(q, st.fids, st.pos, st.rot, st.jac)
                err6[:, :3] = st.target_p - st.pos
                r_err = st.target_r @ st.rot.transpose(0, 2, 1)
                for j in st.rot_rows:
                    err6[j, 3:] = log3(r_err[j])
                if (np.abs(err) <= st.tol).all():
                    done = fresh = True
                    break
                it += 1
                a = multiply(st.jac, st.sw_col, out=st.wjac)
                h = dot(a.T, a)
                h += diag
                g = dot(multiply(err, st.sw, out=st.werr), a)
                if lam and (it > 1 or st is not first):
                    g -= lam * difference(q_prev, q)
                if posture is not None:
                    np.subtract(q[19:], nominal, out=pgrad)
                    pgrad *= posture
                    g[18:] -= pgrad
                dq = _box_solve(h, g, lower - q[7:], upper - q[7:])
                step = np.abs(dq).max()
                if step > max_step:
                    dq *= max_step / step
                q = integrate(q, dq)
                fresh = False
                if step < step_tol:
                    done = True
                    break
                if it == st.max_iters:  # capped: no linearization that would go unused
                    break
            iters.append(it)
            converged = done  # the last stage holds every task: its convergence is the solve's
        q[7:] = np.clip(q[7:], POS_LOWER, POS_UPPER)  # guard against round-off at the bounds
        self._q = q
        last = self._stages[-1]
        if fresh and last.covers_layout:
            pos, rot = last.pos, last.rot
            order = np.argsort(last.index)
            pos, rot = pos[order], rot[order]
        else:
            kin.forward(q, self._fids, self._pos, self._rot)
            pos, rot = self._pos, self._rot
        d = targets[:, :3, 3] - pos
        pos_res = np.sqrt(np.einsum("ki,ki->k", d, d))
        cos = (np.einsum("kij,kij->k", targets[:, :3, :3], rot) - 1.0) / 2.0
        rot_res = np.arccos(np.clip(cos, -1.0, 1.0))
        ok = bool(
            pos_res.max() <= self.cfg.accept_pos_m
            and rot_res[self._rot_checked].max(initial=0.0) <= self.cfg.accept_rot_rad
        )
        return RetargetResult(
            kin.from_pin(q),
            self.keypoints,
            targets,
            pos_res,
            rot_res,
            tuple(iters),
            bool(converged),
            ok,
            time.perf_counter() - t0,
        )
