"""GMR-style baseline retargeter (General Motion Retargeting, Ze et al.) for the paper's ablation.

What it keeps from GMR (``general_motion_retargeting/motion_retarget.py``):

* **isotropic per-body scaling**: the root position is scaled in the world by the root's
  factor and every other keypoint's root→keypoint displacement by its own factor, in
  x, y and z alike (SKR scales only the z of the leg displacements);
* an optional shift that puts the lowest foot on the ground (GMR's ``offset_to_ground``);
* two stages of ``mink.FrameTask`` (stage 1: root and feet; stage 2: every keypoint), each
  solved by mink's QP (``solve_ik`` with daqp, ``ConfigurationLimit``, GMR's damping 0.5
  and ``lm_damping=1``) and integrated over ``model.opt.timestep``, repeated while the task
  error drops by more than 1e-3 and at most ``max_iter`` (10) extra times — GMR's loop;
* the MuJoCo model of the same MJCF (keypoint frames added as sites, from the same
  :class:`common.g1.KeypointFrames` as SKR).

Defaults: one factor, ``leg_scale`` = 0.75, for every body (global motion rescaling, the
alternative the paper contrasts SKR with); per-body factors go in ``scale``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import mink
import mujoco
import numpy as np

from common.assets import g1_mjcf_path
from common.errors import ConfigError, FrameError
from common.g1 import JOINT_NAMES, Keypoint, KeypointFrames, layout
from common.geometry import mat_from_quat, quat_from_mat
from common.kinematics import G1Kinematics
from common.messages import KeypointFrame
from services.retarget.base import (
    Retargeter,
    RetargetResult,
    register_retargeter,
    validate_keypoints,
)

__all__ = ["GmrConfig", "GmrRetargeter", "build_mujoco_model"]


def _table1() -> dict[Keypoint, tuple[float, float]]:
    return {
        Keypoint.PELVIS: (100.0, 10.0),
        Keypoint.LEFT_FOOT: (100.0, 10.0),
        Keypoint.RIGHT_FOOT: (100.0, 10.0),
    }


def _table2() -> dict[Keypoint, tuple[float, float]]:
    return {
        Keypoint.PELVIS: (100.0, 10.0),
        Keypoint.LEFT_FOOT: (100.0, 10.0),
        Keypoint.RIGHT_FOOT: (100.0, 10.0),
        Keypoint.LEFT_TCP: (100.0, 10.0),
        Keypoint.RIGHT_TCP: (100.0, 10.0),
        Keypoint.LEFT_KNEE: (10.0, 0.0),
        Keypoint.RIGHT_KNEE: (10.0, 0.0),
    }


@dataclass(frozen=True)
class GmrConfig:
    """GMR-style baseline settings (mink ``FrameTask`` costs are per error component).

    Attributes:
        num_keypoints: 5 (K5) or 7 (K7).
        leg_scale: Isotropic factor for every body without an entry in ``scale``.
        scale: Per-body isotropic factors (GMR's ``human_scale_table``).
        table1: (position_cost, orientation_cost) per keypoint, stage 1.
        table2: (position_cost, orientation_cost) per keypoint, stage 2.
        offset_to_ground: Shift every frame so that the lowest foot is at ``floor_z_m``.
        floor_z_m: Floor height for the foot keypoints [m].
        damping: mink LM damping of the QP (GMR: 0.5).
        max_iter: Extra iterations per stage after the first (GMR: 10).
        error_drop: Continue while the task error drops by more than this (GMR: 1e-3).
        solver: qpsolvers backend (GMR: daqp).
        accept_pos_m: Position residual bound for ``ok`` [m].
        accept_rot_rad: Rotation residual bound for ``ok`` [rad].
    """

    num_keypoints: int = 5
    leg_scale: float = 0.75
    scale: Mapping[Keypoint, float] = field(default_factory=dict)
    table1: Mapping[Keypoint, tuple[float, float]] = field(default_factory=_table1)
    table2: Mapping[Keypoint, tuple[float, float]] = field(default_factory=_table2)
    offset_to_ground: bool = True
    floor_z_m: float = 0.0
    damping: float = 0.5
    max_iter: int = 10
    error_drop: float = 1e-3
    solver: str = "daqp"
    accept_pos_m: float = 0.05
    accept_rot_rad: float = 0.35

    def __post_init__(self) -> None:
        layout(self.num_keypoints)
        if self.max_iter < 0:
            raise ConfigError(f"max_iter must be >= 0, got {self.max_iter}")


def build_mujoco_model(
    frames: KeypointFrames | None = None, mjcf_path: str | None = None
) -> mujoco.MjModel:
    """The G1 MuJoCo model with one site ``kp_<keypoint>`` per keypoint (same frames as SKR)."""
    frames = frames or KeypointFrames()
    spec = mujoco.MjSpec.from_file(str(mjcf_path or g1_mjcf_path()))
    for kp in layout(7):
        parent = frames.parent[kp]
        offset = frames.offset(kp)
        site = spec.site(parent)
        if site is not None:
            body = site.parent
            rot = mat_from_quat(np.asarray(site.quat, dtype=float))
            pos, quat = (
                np.asarray(site.pos, dtype=float) + rot @ offset,
                np.asarray(site.quat, dtype=float),
            )
        else:
            body = spec.body(parent)
            if body is None:
                raise FrameError(f"keypoint {kp.value!r}: no site or body {parent!r} in the MJCF")
            pos, quat = offset, np.array([1.0, 0.0, 0.0, 0.0])
        body.add_site(name=f"kp_{kp.value}", pos=pos, quat=quat)
    model = spec.compile()
    names = tuple(model.joint(i).name for i in range(1, model.njnt))
    if names != JOINT_NAMES:
        raise FrameError(f"MJCF joints are not in SDK order: {names}")
    return model


@register_retargeter("gmr", GmrConfig)
class GmrRetargeter(Retargeter):
    """The GMR-style baseline behind the :class:`Retargeter` interface.

    Args:
        config: Settings; :class:`GmrConfig` () by default.
        kinematics: Pinocchio kinematics used only to report residuals exactly as SKR does.
    """

    def __init__(self, config: GmrConfig | None = None, kinematics: G1Kinematics | None = None):
        self.cfg = cfg = config or GmrConfig()
        self.kin = kinematics or G1Kinematics()
        self.keypoints = layout(cfg.num_keypoints)
        self.model = build_mujoco_model(mjcf_path=self.kin.mjcf_path)
        self.configuration = mink.Configuration(self.model)
        self.limits = [mink.ConfigurationLimit(self.model)]

        def tasks(
            table: Mapping[Keypoint, tuple[float, float]],
        ) -> list[tuple[int, mink.FrameTask]]:
            out = []
            for i, kp in enumerate(self.keypoints):
                if kp in table and max(table[kp]) > 0:
                    wp, wr = table[kp]
                    out.append(
                        (
                            i,
                            mink.FrameTask(
                                f"kp_{kp.value}",
                                "site",
                                position_cost=wp,
                                orientation_cost=wr,
                                lm_damping=1.0,
                            ),
                        )
                    )
            return out

        self._tasks = (tasks(cfg.table1), tasks(cfg.table2))
        self._scale = np.array([cfg.scale.get(kp, cfg.leg_scale) for kp in self.keypoints])
        self._feet = np.array(
            [self.keypoints.index(Keypoint.LEFT_FOOT), self.keypoints.index(Keypoint.RIGHT_FOOT)]
        )
        self._pelvis = self.keypoints.index(Keypoint.PELVIS)
        self._nominal = self.kin.standing_configuration()
        self.reset()

    def reset(self, q: np.ndarray | None = None) -> None:
        q = self._nominal if q is None else np.asarray(q, dtype=float)
        self.configuration.update(np.array(q, dtype=float))

    @property
    def q(self) -> np.ndarray:
        return self.configuration.q.copy()

    def adjust(self, frame: KeypointFrame) -> np.ndarray:
        """GMR's scaling (+ ground offset) of a human frame: robot-frame targets (K, 4, 4)."""
        validate_keypoints(frame, self.keypoints)
        pos = np.asarray(frame.pos_m, dtype=float)
        rot = mat_from_quat(np.asarray(frame.quat, dtype=float))
        root = pos[self._pelvis] * self._scale[self._pelvis]
        pos = root + (pos - pos[self._pelvis]) * self._scale[:, None]
        if self.cfg.offset_to_ground:
            pos[:, 2] += self.cfg.floor_z_m - pos[self._feet, 2].min()
        out = np.zeros((len(self.keypoints), 4, 4))
        out[:, :3, :3] = rot
        out[:, :3, 3] = pos
        out[:, 3, 3] = 1.0
        return out

    def retarget(self, frame: KeypointFrame) -> RetargetResult:
        t0 = time.perf_counter()
        return self._solve(self.adjust(frame), t0)

    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None) -> RetargetResult:
        """IK on robot-frame targets (K, 4, 4), warm-started from ``q_init`` or the last one."""
        t0 = time.perf_counter()
        if q_init is not None:
            self.reset(q_init)
        return self._solve(np.asarray(targets, dtype=float), t0)

    def _solve(self, targets: np.ndarray, t0: float) -> RetargetResult:
        conf, cfg = self.configuration, self.cfg
        dt = self.model.opt.timestep
        for stage in self._tasks:
            for i, task in stage:
                wxyz = quat_from_mat(targets[i, :3, :3])
                task.set_target(mink.SE3(np.concatenate([wxyz, targets[i, :3, 3]])))
        iters = []
        for stage in self._tasks:
            tasks = [t for _, t in stage]

            def error(tasks=tasks) -> float:
                return float(np.linalg.norm(np.concatenate([t.compute_error(conf) for t in tasks])))

            curr = error()
            vel = mink.solve_ik(
                conf, tasks, dt, cfg.solver, damping=cfg.damping, limits=self.limits
            )
            conf.integrate_inplace(vel, dt)
            nxt = error()
            n = 1
            while curr - nxt > cfg.error_drop and n <= cfg.max_iter:
                curr = nxt
                vel = mink.solve_ik(
                    conf, tasks, dt, cfg.solver, damping=cfg.damping, limits=self.limits
                )
                conf.integrate_inplace(vel, dt)
                nxt = error()
                n += 1
            iters.append(n)
        q = conf.q.copy()
        q[3:7] /= np.linalg.norm(q[3:7])
        poses = self.kin.keypoint_poses(q, self.keypoints)
        pos_res = np.linalg.norm(targets[:, :3, 3] - poses[:, :3, 3], axis=1)
        cos = (np.einsum("kij,kij->k", targets[:, :3, :3], poses[:, :3, :3]) - 1.0) / 2.0
        rot_res = np.arccos(np.clip(cos, -1.0, 1.0))
        ok = bool(pos_res.max() <= cfg.accept_pos_m and rot_res.max() <= cfg.accept_rot_rad)
        converged = all(n <= cfg.max_iter for n in iters)
        return RetargetResult(
            q,
            self.keypoints,
            targets,
            pos_res,
            rot_res,
            tuple(iters),
            converged,
            ok,
            time.perf_counter() - t0,
        )
