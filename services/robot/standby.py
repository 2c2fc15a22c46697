"""The bridge's standby standing policy: the controller's tracker, holding the current pose.

When the controller's commands stop (its process killed or stopped), freezing the last
PD target lets a humanoid fall. The bridge therefore keeps a :class:`Standby` warm: the
same tracker checkpoint as the controller (TWIST2), run in the bridge process at 50 Hz.

- While the controller drives, :meth:`Standby.observe` steps the tracker on the live
  state with the reference "hold the pose the robot is in now", and throws the output
  away; the tracker's observation history is then valid at a takeover.
- :meth:`Standby.engage` freezes a standing reference from the current pose: the root
  upright at the current yaw, the measured joints with the legs (and the pelvis height)
  blended into the tracker's default standing pose over ``settle_s``, zero velocities.
- :meth:`Standby.step` runs the tracker on it. Its output blends from the last applied
  command over ``handover_s`` (no jump at the takeover), is clamped into the joint limits
  and to ``max_step_rad`` per tick, and carries the tracker's gains.
- ``step`` returns None, and keeps returning None until the next ``engage``, when the
  standby cannot hold: disabled, a tracker that raises or returns a non-finite target,
  inference slower than ``max_step_s`` for ``slow_ticks`` ticks in a row, or a robot
  already falling (tilt above ``fall_tilt_rad``, or base height below ``fall_height_m``
  where the backend reports a base pose). The bridge then damps.

The tracker code is the controller's own (the shared :mod:`tracking` package): the
standby runs the very checkpoint and observation the controller runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.bounds import NonNegative, Positive, check_bounds
from common.errors import ConfigError
from common.g1 import NUM_JOINTS, POS_LOWER, POS_UPPER
from common.geometry import mat_from_quat
from common.messages import JointCommand, RobotState, now_ns
from tracking.reference import ReferenceTarget, yaw_from_quat
from tracking.tracker import Tracker
from tracking.twist2 import DEFAULT_TWIST2_POLICY, Twist2Config, Twist2Tracker

__all__ = ["STANDBY_SOURCE", "Standby", "StandbyConfig"]

#: ``source`` and ``mode`` of the commands the standby produces.
STANDBY_SOURCE = "standby"
_LEGS = slice(0, 12)  # SDK order: left leg 0-5, right leg 6-11


@dataclass(frozen=True)
class StandbyConfig:
    """The standby standing policy of the robot bridge.

    Attributes:
        enabled: Keep a standby; without it the bridge damps when the commands stop.
        policy_path: TWIST2 ONNX checkpoint (the controller's default).
        threads: onnxruntime intra-op threads.
        handover_s: The output blends from the last applied command into the tracker's
            over this long after ``engage`` [s].
        settle_s: The reference's legs and pelvis height blend from the pose at
            ``engage`` into the standing pose over this long [s].
        stand_height_m: Pelvis height of the standing reference; also the reference
            height when the backend reports no base pose (the real G1) [m].
        max_step_rad: Largest change of any q_des between two standby ticks [rad].
        fall_tilt_rad: Pelvis tilt from upright beyond which the robot is falling [rad].
        fall_height_m: Base height below which the robot is falling (needs a base pose) [m].
        max_step_s: A tracker step slower than this is slow [s].
        slow_ticks: Consecutive slow steps after which the standby gives up (N).
    """

    enabled: bool = True
    policy_path: str = DEFAULT_TWIST2_POLICY
    threads: int = 1
    handover_s: NonNegative[float] = 0.1
    settle_s: NonNegative[float] = 1.0
    stand_height_m: Positive[float] = 0.78
    max_step_rad: Positive[float] = 0.25
    fall_tilt_rad: float = 0.8
    fall_height_m: float = 0.4
    max_step_s: Positive[float] = 0.015
    slow_ticks: int = 3

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.slow_ticks < 1 or not 0 < self.fall_tilt_rad < np.pi or self.fall_height_m < 0:
            raise ConfigError(
                "slow_ticks must be >= 1, fall_tilt_rad in (0, pi) rad and fall_height_m >= 0"
            )


def _tilt_rad(state: RobotState) -> float:
    """Angle between the pelvis z axis and the world's [rad]."""
    return float(np.arccos(np.clip(mat_from_quat(state.imu_quat)[2, 2], -1.0, 1.0)))


class Standby:
    """The standby, driven by the bridge at the tracker's rate (50 Hz); one thread.

    Args:
        cfg: Its configuration.
        dt_s: Tick period [s].

    Attributes:
        engaged: ``engage`` was called and ``disengage`` not since.
        fault: Why ``step`` returns None (``disabled``, ``fall``,
            ``tracker_error``, ``nonfinite``, ``slow``); None while it holds.
        step_s: Duration of the last tracker step, in ``observe`` or ``step`` [s].
        observe_errors: Tracker exceptions in ``observe`` (each resets its history).
    """

    def __init__(self, cfg: StandbyConfig = StandbyConfig(), dt_s: float = 0.02):
        self.cfg = cfg
        self.dt_s = dt_s
        self.tracker: Tracker | None = (
            Twist2Tracker(Twist2Config(policy_path=cfg.policy_path, threads=cfg.threads))
            if cfg.enabled
            else None
        )
        self.engaged = False
        self.fault: str | None = None
        self.step_s = 0.0
        self.observe_errors = 0
        self._last_applied: np.ndarray | None = None
        self._k = 0
        self._slow = 0
        self._q_from = self._q_prev = self._q_ref0 = self._q_stand = np.zeros(NUM_JOINTS)
        self._z0 = cfg.stand_height_m
        self._quat = np.array([1.0, 0.0, 0.0, 0.0])

    def _target(self, q_ref: np.ndarray, z_m: float, quat: np.ndarray) -> ReferenceTarget:
        z3 = np.zeros(3)
        return ReferenceTarget(np.array([0.0, 0.0, z_m]), quat, q_ref, np.zeros(NUM_JOINTS), z3, z3)

    def _upright(self, state: RobotState) -> tuple[float, np.ndarray]:
        """(pelvis height [m], upright quaternion at the current yaw) from the base pose, else the
        IMU."""
        quat = state.base_quat if state.base_quat is not None else state.imu_quat
        yaw = yaw_from_quat(quat)
        z = float(state.base_pos_m[2]) if state.base_pos_m is not None else self.cfg.stand_height_m
        return z, np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])

    def _run(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        assert self.tracker is not None  # observe() and step() run only with a tracker
        t0 = time.perf_counter()
        try:
            return self.tracker.step(state, target)
        finally:
            self.step_s = time.perf_counter() - t0

    def observe(self, state: RobotState, applied: JointCommand | None) -> None:
        """While the controller drives: keep the tracker's history warm (once per tick).

        Args:
            state: The newest robot state.
            applied: The last command the bridge applied (``engage``'s fallback blend start).
        """
        if self.tracker is None or self.engaged:
            return
        if applied is not None:
            self._last_applied = np.array(applied.q_des, dtype=float)
        z, quat = self._upright(state)
        try:
            self._run(state, self._target(np.array(state.q, dtype=float), z, quat))
        except Exception:  # noqa: BLE001 - a failing warm-up must not take the bridge down
            self.observe_errors += 1
            self.tracker.reset()

    def engage(self, state: RobotState, last_q_des: np.ndarray | None) -> None:
        """Take over: freeze the standing reference from the current pose (keeps the tracker's
        history).

        Args:
            state: The newest robot state.
            last_q_des: The last applied q_des (SDK order) [rad]; the output blends from it
                (default: the last command ``observe`` saw, else the measured joints).
        """
        self.engaged = True
        self.fault = None if self.tracker is not None else "disabled"
        self._k = self._slow = 0
        q_meas = np.array(state.q, dtype=float)
        q_from = last_q_des if last_q_des is not None else self._last_applied
        q_from = q_meas if q_from is None else np.asarray(q_from, dtype=float)
        self._q_from = self._q_prev = np.clip(q_from, POS_LOWER, POS_UPPER)
        if self.tracker is None:
            return
        self._q_ref0 = q_meas
        self._q_stand = q_meas.copy()
        self._q_stand[_LEGS] = self.tracker.default_joint_pos[_LEGS]
        self._z0, self._quat = self._upright(state)

    def step(self, state: RobotState) -> JointCommand | None:
        """One tick while engaged; None: the standby cannot hold, the bridge damps.

        q_des = clamp((1 − b) q_from + b q_track), b = min(1, (k + 1) / n_handover), where
        q_track is the tracker's output for the reference (1 − a) q_engage + a q_stand,
        a = min(1, k / n_settle), at tick k since ``engage``.
        """
        if not self.engaged or self.fault is not None:
            return None
        assert self.tracker is not None  # engage() set the fault "disabled" without one
        if _tilt_rad(state) > self.cfg.fall_tilt_rad or (
            state.base_pos_m is not None and state.base_pos_m[2] < self.cfg.fall_height_m
        ):
            self.fault = "fall"
            return None
        n_settle = max(1, round(self.cfg.settle_s / self.dt_s))
        a = min(1.0, self._k / n_settle)
        q_ref = (1 - a) * self._q_ref0 + a * self._q_stand
        z = (1 - a) * self._z0 + a * self.cfg.stand_height_m
        try:
            q_track = np.asarray(self._run(state, self._target(q_ref, z, self._quat)), dtype=float)
        except Exception:  # noqa: BLE001 - a failing tracker is a reason to damp, not a crash
            self.fault = "tracker_error"
            return None
        if q_track.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q_track)):
            self.fault = "nonfinite"
            return None
        self._slow = self._slow + 1 if self.step_s > self.cfg.max_step_s else 0
        if self._slow >= self.cfg.slow_ticks:
            self.fault = "slow"
            return None
        n_hand = max(1, round(self.cfg.handover_s / self.dt_s))
        b = min(1.0, (self._k + 1) / n_hand)
        q = (1 - b) * self._q_from + b * q_track
        s = self.cfg.max_step_rad
        q = np.clip(np.clip(q, self._q_prev - s, self._q_prev + s), POS_LOWER, POS_UPPER)
        self._q_prev = q
        self._k += 1
        return JointCommand(
            stamp_ns=now_ns(),
            source=STANDBY_SOURCE,
            q_des=q,
            kp=self.tracker.kp.copy(),
            kd=self.tracker.kd.copy(),
            mode=STANDBY_SOURCE,
        )

    def disengage(self) -> None:
        """The controller is back: stop driving; ``observe`` keeps the tracker warm again."""
        self.engaged = False
        self.fault = None
