"""Motion-tracking policies exported in the mjlab / BeyondMimic convention.

mjlab's exporter (``tasks/tracking/rl/exporter.py``) writes the policy with ONNX
``metadata_props``: ``joint_names``, ``default_joint_pos``, ``joint_stiffness``,
``joint_damping``, ``action_scale`` (comma-separated) and ``observation_names`` (the
policy observation terms, concatenated in that order). The metadata, not this code,
decides gains, defaults and scales. The exported graph also embeds its training motion
(input ``time_step``); we feed our own reference through the observation instead and
read only the ``actions`` output.

Observation terms understood here (per-joint terms in the policy's joint order):
``command`` (reference joint pos and vel, 2N), ``motion_anchor_pos_b`` (3),
``motion_anchor_ori_b`` (6-D rotation, 6), ``base_lin_vel`` (3), ``base_ang_vel`` (3),
``projected_gravity`` (3), ``joint_pos`` (relative to default, N), ``joint_vel`` (N),
``actions`` (previous action, N). The anchor is the root (pelvis).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.g1 import JOINT_NAMES, NUM_JOINTS
from common.geometry import mat_from_quat
from common.messages import RobotState
from tracking.reference import ReferenceTarget
from tracking.tracker import Tracker, register_tracker
from tracking.twist2 import load_onnx, run_onnx

__all__ = ["REQUIRED_METADATA", "MjlabConfig", "MjlabOnnxTracker", "read_metadata"]

REQUIRED_METADATA = (
    "joint_names",
    "default_joint_pos",
    "joint_stiffness",
    "joint_damping",
    "action_scale",
    "observation_names",
)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file, as onnxruntime reports them."""
    sess = load_onnx(path)
    return dict(sess.get_modelmeta().custom_metadata_map)


def _floats(meta: dict[str, str], key: str, n: int, path: object) -> np.ndarray:
    try:
        vals = np.array([float(v) for v in meta[key].split(",")])
    except ValueError as err:
        raise ConfigError(
            f"{path}: metadata {key!r} is not a comma-separated list of numbers ({err})"
        ) from None
    if vals.size == 1:
        vals = np.full(n, vals[0])
    if vals.size != n or not np.all(np.isfinite(vals)):
        raise ConfigError(f"{path}: metadata {key!r} has {vals.size} finite values, expected {n}")
    return vals


class _Terms:
    """Observation term builders by name; each returns a vector in the policy's joint order."""

    def __init__(self, tracker: MjlabOnnxTracker):
        self.t = tracker

    def command(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        p = self.t.perm
        return np.concatenate([r.joint_pos[p], r.joint_vel[p]])

    def motion_anchor_pos_b(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        pos, rot = self.t.base_pose(s)
        return rot.T @ (r.root_pos_m - pos)

    def motion_anchor_ori_b(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        _, rot = self.t.base_pose(s)
        rel = rot.T @ mat_from_quat(r.root_quat)
        return rel[:, :2].reshape(-1)  # mjlab flattens the first two columns row by row

    def base_lin_vel(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        if s.base_lin_vel is None:
            raise ConfigError(
                "observation 'base_lin_vel' needs a base velocity estimate; this robot state has"
                " none"
            )
        return mat_from_quat(s.imu_quat).T @ s.base_lin_vel

    def base_ang_vel(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        return np.asarray(s.imu_gyro, dtype=float)

    def projected_gravity(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        return mat_from_quat(s.imu_quat).T @ np.array([0.0, 0.0, -1.0])

    def joint_pos(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        return (np.asarray(s.q) - self.t.default_joint_pos)[self.t.perm]

    def joint_vel(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        return np.asarray(s.dq)[self.t.perm]

    def actions(self, s: RobotState, r: ReferenceTarget) -> np.ndarray:
        return self.t.last_action.astype(float)


KNOWN_TERMS = (
    "command",
    "motion_anchor_pos_b",
    "motion_anchor_ori_b",
    "base_lin_vel",
    "base_ang_vel",
    "projected_gravity",
    "joint_pos",
    "joint_vel",
    "actions",
)


@dataclass(frozen=True)
class MjlabConfig:
    """A tracking policy exported in the mjlab / BeyondMimic convention (ONNX metadata).

    Attributes:
        policy_path: The exported ONNX file.
        allow_reorder: Accept a policy whose ``joint_names`` are the G1's joints in
            another order and permute; by default another order is refused, so a model
            exported for a different joint convention is never run by accident.
        threads: onnxruntime intra-op threads.
    """

    policy_path: str
    allow_reorder: bool = False
    threads: int = 1


@register_tracker("mjlab", MjlabConfig)
class MjlabOnnxTracker(Tracker):
    """A BeyondMimic-style tracking policy whose ONNX metadata drives the controller.

    Args:
        config: Its settings.

    Raises:
        ConfigError: a metadata key is missing or malformed, the joints are not the
            G1's 29 (or not in SDK order without ``allow_reorder``), an observation term
            is unknown, or the terms do not add up to the model's input size.
    """

    def __init__(self, config: MjlabConfig):
        policy_path, allow_reorder = config.policy_path, config.allow_reorder
        self.session = load_onnx(policy_path, config.threads)
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = [k for k in REQUIRED_METADATA if k not in meta]
        if missing:
            raise ConfigError(
                f"{policy_path} lacks ONNX metadata {missing}; an mjlab-convention policy carries "
                f"{', '.join(REQUIRED_METADATA)}"
            )
        names = [n.strip() for n in meta["joint_names"].split(",")]
        unknown = [n for n in names if n not in JOINT_NAMES]
        if unknown or len(set(names)) != NUM_JOINTS or len(names) != NUM_JOINTS:
            raise ConfigError(
                f"{policy_path}: joint_names must be the G1's {NUM_JOINTS} joints once each; "
                f"unknown {unknown}, got {len(names)} names; valid joints: {', '.join(JOINT_NAMES)}"
            )
        if tuple(names) != JOINT_NAMES and not allow_reorder:
            # the first difference (the lengths may differ too)
            i = next(k for k, (a, b) in enumerate(zip(names, JOINT_NAMES, strict=False)) if a != b)
            raise ConfigError(
                f"{policy_path}: joint {i} is {names[i]!r} where the Unitree SDK order has "
                f"{JOINT_NAMES[i]!r}; export in SDK order or pass allow_reorder=True to permute"
            )
        #: perm[k] = SDK index of the policy's k-th joint.
        self.perm = np.array([JOINT_NAMES.index(n) for n in names])
        n = NUM_JOINTS
        sdk = np.empty(n, dtype=int)
        sdk[self.perm] = np.arange(n)
        self._to_sdk = sdk  # policy-order vector v → SDK order v[_to_sdk]
        self.default_joint_pos = _floats(meta, "default_joint_pos", n, policy_path)[self._to_sdk]
        self.kp = _floats(meta, "joint_stiffness", n, policy_path)[self._to_sdk]
        self.kd = _floats(meta, "joint_damping", n, policy_path)[self._to_sdk]
        self.action_scale = _floats(meta, "action_scale", n, policy_path)[self._to_sdk]
        self.observation_names = [
            t.strip() for t in meta["observation_names"].split(",") if t.strip()
        ]
        terms = _Terms(self)
        bad = [t for t in self.observation_names if t not in KNOWN_TERMS]
        if bad:
            raise ConfigError(
                f"{policy_path}: unknown observation terms {bad}; known terms:"
                f" {', '.join(KNOWN_TERMS)}"
            )
        self._terms: list[Callable[[RobotState, ReferenceTarget], np.ndarray]] = [
            getattr(terms, t) for t in self.observation_names
        ]
        sizes = {
            "command": 2 * n,
            "motion_anchor_pos_b": 3,
            "motion_anchor_ori_b": 6,
            "base_lin_vel": 3,
            "base_ang_vel": 3,
            "projected_gravity": 3,
            "joint_pos": n,
            "joint_vel": n,
            "actions": n,
        }
        self.obs_dim = sum(sizes[t] for t in self.observation_names)
        inputs = {i.name: i for i in self.session.get_inputs()}
        self._obs_name = "obs" if "obs" in inputs else next(iter(inputs))
        want = inputs[self._obs_name].shape[-1]
        if isinstance(want, int) and want != self.obs_dim:
            raise ConfigError(
                f"{policy_path}: observation terms {self.observation_names} make {self.obs_dim} "
                f"inputs but the model takes {want}"
            )
        self._extra = {
            k: np.zeros([d if isinstance(d, int) else 1 for d in v.shape], np.float32)
            for k, v in inputs.items()
            if k != self._obs_name
        }  # e.g. time_step
        outputs = [o.name for o in self.session.get_outputs()]
        self._out = "actions" if "actions" in outputs else outputs[0]
        self.control_dt_s = 0.02
        self._infer_s = 0.0
        self.reset()

    def reset(self) -> None:
        self.last_action = np.zeros(NUM_JOINTS, np.float32)

    def base_pose(self, s: RobotState) -> tuple[np.ndarray, np.ndarray]:
        pos = s.base_pos_m if s.base_pos_m is not None else np.zeros(3)
        return np.asarray(pos, float), mat_from_quat(s.imu_quat)

    def observation(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        return np.concatenate([f(state, target) for f in self._terms]).astype(np.float32)

    def step(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        obs = self.observation(state, target)
        t0 = time.perf_counter()
        out = run_onnx(self.session, self._out, {self._obs_name: obs[None, :], **self._extra})[0]
        self._infer_s = time.perf_counter() - t0
        self.last_action = out.astype(np.float32)
        return self.default_joint_pos + self.action_scale * out.astype(float)[self._to_sdk]

    @property
    def last_inference_s(self) -> float:
        return self._infer_s
