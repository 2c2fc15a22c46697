"""TWIST2's general motion-tracking policy (amazon-far/TWIST2, ``twist2_1017_25k.onnx``).

Observation (1432) = [obs(t) (127), the 10 previous obs oldest first (zeros at start),
mimic(t) (35)], obs = [mimic (35), proprio (92)]:
- mimic = [ref root lin vel x, y in the ref root frame, ref root height, ref roll,
  ref pitch, ref yaw rate in the ref root frame, 29 ref joints];
- proprio = [pelvis gyro × 0.25, pelvis roll, pitch, q − q0, q̇ × 0.05 (ankles zeroed),
  previous raw action].
q_des = q0 + 0.5 · clip(a, −10, 10). Facts from ``deploy_real/server_low_level_g1_sim.py``
and ``server_motion_lib.py`` of TWIST2, summarised in ../shared/third_party/twist2/README.md.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import AssetError, ConfigError
from common.g1 import DEFAULT_JOINT_POS
from common.messages import RobotState
from tracking.reference import ReferenceTarget, root_frame_velocity, rpy_from_quat
from tracking.tracker import Tracker, register_tracker

__all__ = [
    "DEFAULT_TWIST2_POLICY",
    "TWIST2_KD",
    "TWIST2_KP",
    "Twist2Config",
    "Twist2Tracker",
    "mimic_obs",
]

_REPO_ROOT = Path(__file__).resolve().parents[1]
#: Relative to the repository root (or the working directory).
DEFAULT_TWIST2_POLICY = "../shared/third_party/twist2/twist2_1017_25k.onnx"
TWIST2_KP = np.array(
    [100, 100, 100, 150, 40, 40] * 2 + [150] * 3 + [40, 40, 40, 40, 4, 4, 4] * 2, dtype=float
)
TWIST2_KD = np.array(
    [2, 2, 2, 4, 2, 2] * 2 + [4] * 3 + [5, 5, 5, 5, 0.2, 0.2, 0.2] * 2, dtype=float
)
for _a in (TWIST2_KP, TWIST2_KD):
    _a.setflags(write=False)

_ANKLES = [4, 5, 10, 11]
N_MIMIC, N_OBS, HISTORY = 35, 127, 10
OBS_DIM = N_OBS * (HISTORY + 1) + N_MIMIC  # 1432


def mimic_obs(target: ReferenceTarget) -> np.ndarray:
    """TWIST2's 35-D mimic observation of a reference target."""
    v_local, w_local = root_frame_velocity(target)
    rpy = rpy_from_quat(target.root_quat)
    return np.concatenate(
        [v_local[:2], target.root_pos_m[2:3], rpy[:2], w_local[2:3], target.joint_pos]
    )


def load_onnx(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session; ``AssetError`` naming the path if it is missing."""
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file() and not p.is_absolute():
        p = _REPO_ROOT / p  # relative paths also resolve against the repository root
    if not p.is_file():
        raise AssetError(
            f"policy file {p} not found (absolute: {p.resolve()}); point the tracker's "
            "policy_path at a copy of the ONNX file"
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])


def run_onnx(session, output: str | None, feed: dict[str, np.ndarray]) -> np.ndarray:
    """The output named ``output`` (the first when None) of one ``session.run`` on ``feed``.

    Raises:
        AssetError: The model's output is not a dense tensor (a sparse tensor, sequence or map).
    """
    out = session.run(None if output is None else [output], feed)[0]
    if not isinstance(out, np.ndarray):
        raise AssetError(
            f"the policy's output {output or 0} is a {type(out).__name__}, not a tensor"
        )
    return out


@dataclass(frozen=True)
class Twist2Config:
    """TWIST2, the general motion tracker (the default).

    Attributes:
        policy_path: The ONNX file (default: the shared third-party copy); a relative path
            also resolves against the repository root.
        threads: onnxruntime intra-op threads (1 keeps the 50 Hz loop predictable).
    """

    policy_path: str = DEFAULT_TWIST2_POLICY
    threads: int = 1


@register_tracker("twist2", Twist2Config)
class Twist2Tracker(Tracker):
    """TWIST2 in onnxruntime.

    Args:
        config: Its settings (default: :class:`Twist2Config`).
    """

    def __init__(self, config: Twist2Config | None = None):
        cfg = config or Twist2Config()
        policy_path = cfg.policy_path
        self.session = load_onnx(policy_path, cfg.threads)
        inp = self.session.get_inputs()[0]
        if inp.shape[-1] != OBS_DIM:
            raise ConfigError(
                f"{policy_path} takes {inp.shape[-1]} inputs; a TWIST2 policy takes {OBS_DIM}"
            )
        self._input = inp.name
        self.default_joint_pos = DEFAULT_JOINT_POS.copy()
        self.kp = TWIST2_KP.copy()
        self.kd = TWIST2_KD.copy()
        self.action_scale = 0.5
        self.action_clip = 10.0
        self.control_dt_s = 0.02
        self._infer_s = 0.0
        self.reset()

    def reset(self) -> None:
        self._history: deque[np.ndarray] = deque(
            [np.zeros(N_OBS, np.float32) for _ in range(HISTORY)], maxlen=HISTORY
        )
        self.last_action = np.zeros(29, np.float32)

    def observation(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        """The 1432-D observation; pushes obs(t) into the history."""
        dq = np.array(state.dq, dtype=float)
        dq[_ANKLES] = 0.0
        proprio = np.concatenate(
            [
                np.asarray(state.imu_gyro) * 0.25,
                rpy_from_quat(state.imu_quat)[:2],
                np.asarray(state.q) - self.default_joint_pos,
                dq * 0.05,
                self.last_action,
            ]
        )
        mimic = mimic_obs(target)
        obs_t = np.concatenate([mimic, proprio]).astype(np.float32)
        full = np.concatenate([obs_t, np.concatenate(self._history), mimic.astype(np.float32)])
        self._history.append(obs_t)
        return full

    def step(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        obs = self.observation(state, target)
        t0 = time.perf_counter()
        action = run_onnx(self.session, None, {self._input: obs[None, :]})[0]
        self._infer_s = time.perf_counter() - t0
        self.last_action = action.astype(np.float32)
        return self.default_joint_pos + self.action_scale * np.clip(
            action.astype(float), -self.action_clip, self.action_clip
        )

    @property
    def last_inference_s(self) -> float:
        return self._infer_s
