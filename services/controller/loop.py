"""One controller tick, independent of where state and references come from.

:class:`ControllerCore` turns (newest robot state, references received since the last
tick) into one :class:`~common.messages.JointCommand` (or none), through the tracker and
the safety state machine. The bus service (``service.py``) and the lockstep evaluation
(:func:`run_lockstep`) both drive it, so what is tested offline is what runs online.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.errors import BifrostError, OutOfOrderError
from common.g1 import POS_LOWER, POS_UPPER
from common.geometry import mat_from_quat
from common.messages import Heartbeat, JointCommand, Reference, RobotState, SafetyCommand, now_ns
from services.controller.config import ControllerConfig, DriftConfig
from services.controller.safety import Fault, Mode, SafetySupervisor
from tracking.arm_correction import ArmCorrector
from tracking.reference import (
    ReferenceTarget,
    ReferenceWindow,
    check_stamp,
    rpy_from_quat,
    wrap_angle,
)
from tracking.tracker import Tracker, make_tracker

__all__ = [
    "LOCKSTEP_T0_NS",
    "ControllerCore",
    "DriftCorrector",
    "TickInfo",
    "correct_drift",
    "run_lockstep",
]


def _deadband(x: np.ndarray | float, width: float) -> np.ndarray | float:
    return np.sign(x) * np.maximum(np.abs(x) - width, 0.0)


def correct_drift(
    target: ReferenceTarget,
    state: RobotState,
    cfg: DriftConfig,
    gate: float = 1.0,
    yaw_gate: float | None = None,
) -> ReferenceTarget:
    """The target with root velocities corrected from the root position/yaw error.

    The corrected world velocity v_cmd is re-expressed so that the tracker, which reads
    the velocity in the reference root frame, sees v_cmd in the robot's own heading:
    v' = Rz(ψ_ref − ψ) v_cmd. ``gate`` ∈ [0, 1] scales the position correction and
    ``yaw_gate`` (default: ``gate``) the yaw correction (see
    :class:`~services.controller.config.DriftConfig`).
    """
    if state.base_pos_m is None or state.base_quat is None:
        return target
    err = np.asarray(target.root_pos_m[:2]) - np.asarray(state.base_pos_m[:2])
    norm = float(np.linalg.norm(err))
    err = err * (max(norm - cfg.deadband_m, 0.0) / norm) if norm > 0 else err
    dv = gate * np.clip(cfg.kp_pos * err, -cfg.max_correction_m_s, cfg.max_correction_m_s)
    yaw_ref = rpy_from_quat(target.root_quat)[2]
    yaw = rpy_from_quat(state.base_quat)[2]
    dyaw = float(wrap_angle(yaw_ref - yaw))
    dw = (gate if yaw_gate is None else yaw_gate) * float(
        np.clip(
            cfg.kp_yaw * _deadband(dyaw, cfg.deadband_rad),
            -cfg.max_yaw_correction_rad_s,
            cfg.max_yaw_correction_rad_s,
        )
    )
    v_cmd = np.array(target.root_lin_vel_w, dtype=float)
    v_cmd[:2] += dv
    c, s = np.cos(dyaw), np.sin(dyaw)
    v_new = v_cmd.copy()
    v_new[0], v_new[1] = c * v_cmd[0] - s * v_cmd[1], s * v_cmd[0] + c * v_cmd[1]
    w_new = np.array(target.root_ang_vel_w, dtype=float)
    w_new += mat_from_quat(target.root_quat)[:, 2] * dw  # about the reference root's z axis
    return ReferenceTarget(
        target.root_pos_m,
        target.root_quat,
        target.joint_pos,
        target.joint_vel,
        v_new,
        w_new,
        target.stamp_ns,
        target.seq,
    )


def _ramp01(x: float, lo: float, hi: float) -> float:
    """0 below ``lo``, 1 above ``hi``, linear between."""
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0)) if hi > lo else float(x >= hi)


class DriftCorrector:
    """:func:`correct_drift` with the motion gates of
    :class:`~services.controller.config.DriftConfig`.

    The gates follow the reference's *sustained* root motion: its world velocity and yaw
    rate low-passed with the time constant ``gate_decay_s``, so that the sway of the
    pelvis from foot to foot (a turn on the spot moves it at up to 0.15 m/s, back and
    forth) opens no position correction, and the gate does not flicker between the
    steps of a walk. Position: |v̄_xy| ramped from 0 at ``gate_speed_min_m_s`` to 1 at
    ``gate_speed_m_s``; yaw: the larger of that and |ω̄_z| ramped likewise; both at least
    ``gate_floor`` (``speed_gate``: the position gate without the floor).
    """

    def __init__(self, cfg: DriftConfig, dt_s: float):
        self.cfg = cfg
        self._alpha = 1.0 - float(np.exp(-dt_s / cfg.gate_decay_s)) if cfg.gate_decay_s > 0 else 1.0
        self.reset()

    def reset(self) -> None:
        self._v = np.zeros(2)
        self._w = 0.0
        self.gate = self.yaw_gate = self.speed_gate = 0.0

    def update_gates(self, target: ReferenceTarget) -> None:
        """Advance the low-passes and set ``gate``, ``yaw_gate`` from ``target``'s motion."""
        cfg = self.cfg
        self._v += self._alpha * (np.asarray(target.root_lin_vel_w[:2], dtype=float) - self._v)
        self._w += self._alpha * (float(target.root_ang_vel_w[2]) - self._w)
        speed = _ramp01(float(np.linalg.norm(self._v)), cfg.gate_speed_min_m_s, cfg.gate_speed_m_s)
        turn = _ramp01(abs(self._w), cfg.gate_yaw_rate_min_rad_s, cfg.gate_yaw_rate_rad_s)
        self.speed_gate = speed
        self.gate = max(speed, cfg.gate_floor)
        self.yaw_gate = max(speed, turn, cfg.gate_floor)

    def __call__(self, target: ReferenceTarget, state: RobotState) -> ReferenceTarget:
        self.update_gates(target)
        return correct_drift(target, state, self.cfg, self.gate, self.yaw_gate)


@dataclass
class TickInfo:
    """Figures of one tick (what the heartbeat reports)."""

    mode: Mode
    faults: frozenset[Fault]
    joint_error_rad: float = float("nan")
    root_error_m: float = float("nan")
    yaw_error_rad: float = float("nan")
    policy_s: float = 0.0
    compute_s: float = 0.0
    reference_age_ticks: int = 0
    drift_gate: float = 0.0
    drift_yaw_gate: float = 0.0
    arm_s: float = 0.0  # the arm correction's solve, when enabled [s]


@dataclass
class _Counters:
    references: int = 0
    commands: int = 0
    faults: dict[str, int] = field(default_factory=dict)
    rejected: collections.Counter[str] = field(
        default_factory=collections.Counter
    )  # by error class
    last_rejection: str = ""


#: A robot-bridge heartbeat this long after the last applied safety command sets the
#: controller's e-stop latch to the bridge's [s] (the heartbeat then reflects a settled latch).
BRIDGE_SYNC_S = 1.0


class ControllerCore:
    """Reference window + tracker + safety: one :meth:`tick` per control period.

    Thread-safe :meth:`push_reference` and :meth:`push_safety` (Zenoh callbacks call
    them); :meth:`tick` from the loop's own thread. A reference stamped beyond
    ``cfg.reference_limits`` around the tick's clock, or not newer than the newest in the
    window, is rejected and counted by error class (``counters.rejected``): it never
    enters the window, so a far-future stamp cannot make later references look out of
    order. Safety commands are applied at the start of the next tick.
    """

    def __init__(self, cfg: ControllerConfig, tracker: Tracker | None = None):
        self.cfg = cfg
        self.tracker = tracker or make_tracker(cfg.tracker)
        self.safety = SafetySupervisor(cfg.safety, cfg.dt_s)
        self.window = ReferenceWindow(
            cfg.reference_window, cfg.reference_span, limits=cfg.reference_limits
        )
        self.drift = DriftCorrector(cfg.drift, cfg.dt_s)
        self.arm = ArmCorrector(cfg.arm) if cfg.arm.enabled else None
        self._blend_from: tuple[np.ndarray, float | None] | None = None
        self._blend_k = 0
        self.counters = _Counters()
        self._inbox: deque[Reference] = deque(maxlen=64)
        self._safety_inbox: deque[SafetyCommand] = deque(maxlen=64)
        self._bridge_estop: tuple[bool, int] | None = (
            None  # (latched, stamp_ns) of the newest bridge heartbeat
        )
        self._last_safety_ns = 0  # this host's clock when the last safety command was applied [ns]
        self._lock = threading.Lock()
        self._ticks_without_ref = 10**9
        self._was_running = False
        self.source = cfg.service

    def push_reference(self, ref: Reference) -> None:
        with self._lock:
            self._inbox.append(ref)

    def push_safety(self, cmd: SafetyCommand) -> None:
        with self._lock:
            self._safety_inbox.append(cmd)

    def push_bridge_heartbeat(self, beat: Heartbeat) -> None:
        """The robot bridge's heartbeat: its e-stop latch is the truth the controller follows.

        A safety command can be missed (a controller that was stopped for longer than its
        Zenoh lease lost its session meanwhile); a bridge heartbeat stamped more than
        ``BRIDGE_SYNC_S`` after the last safety command this core applied makes the
        controller's e-stop latch agree with the bridge's (latch, or re-arm).
        """
        estop = beat.info.get("estop")
        if isinstance(estop, bool):
            with self._lock:
                self._bridge_estop = (estop, beat.stamp_ns)

    def _reject(self, err: BifrostError) -> None:
        self.counters.rejected[type(err).__name__] += 1
        self.counters.last_rejection = f"{type(err).__name__}: {err}"

    def _drain(self, now: int) -> int:
        with self._lock:
            refs = list(self._inbox)
            self._inbox.clear()
            safety = list(self._safety_inbox)
            self._safety_inbox.clear()
            bridge, self._bridge_estop = self._bridge_estop, None
        if safety:
            self._last_safety_ns = now
        elif (
            bridge is not None
            and bridge[1] - self._last_safety_ns > BRIDGE_SYNC_S * 1e9
            and bridge[0] != self.safety.estopped
        ):
            if bridge[0]:
                self.safety.estop("estop: the robot bridge's latch (a missed safety command)")
            else:
                self.safety.rearm()
        for cmd in safety:
            if cmd.action == "estop":
                self.safety.estop(f"estop: {cmd.reason}" if cmd.reason else "estop")
            else:
                self.safety.rearm()
        new = 0
        for r in refs:
            try:
                check_stamp(r, now, self.cfg.reference_limits)
                if not self.window.push(r):
                    newest = self.window.newest
                    assert newest is not None  # push refuses a reference only against one
                    raise OutOfOrderError(
                        f"reference seq {r.seq} is not newer than the newest, seq {newest.seq}"
                    )
                new += 1
            except BifrostError as err:
                self._reject(err)
        self.counters.references += new
        return new

    def _start_blend(self, tgt: ReferenceTarget, state: RobotState, mode: Mode) -> ReferenceTarget:
        """Blend the reference from the measured pose when leaving damping (``start_blend_s``)."""
        n = int(round(self.cfg.start_blend_s / self.cfg.dt_s))
        if n <= 0:
            return tgt
        if mode is Mode.DAMPING:  # the tick a ramp starts on is still a damping tick
            z = None if state.base_pos_m is None else float(state.base_pos_m[2])
            self._blend_from, self._blend_k = (np.array(state.q, dtype=float), z), 0
            self.drift.reset()
        if self._blend_from is None:
            return tgt
        a = min(1.0, self._blend_k / n)
        self._blend_k += 1
        q0, z0 = self._blend_from
        if a >= 1.0:
            self._blend_from = None
        pos = np.array(tgt.root_pos_m, dtype=float)
        if z0 is not None:
            pos[2] = (1 - a) * z0 + a * pos[2]
        return dataclasses.replace(
            tgt, root_pos_m=pos, joint_pos=(1 - a) * q0 + a * np.asarray(tgt.joint_pos)
        )

    def faults_of(self, state: RobotState | None) -> set[Fault]:
        faults: set[Fault] = set()
        if (
            self._ticks_without_ref >= self.cfg.safety.stale_reference_ticks
            or self.window.newest is None
        ):
            faults.add(Fault.REFERENCE_STALE)
        if state is None:
            faults.add(Fault.STATE_STALE)
            return faults
        arrays = (state.q, state.dq, state.imu_quat, state.imu_gyro)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            faults.add(Fault.NONFINITE)
            return faults
        tol = self.cfg.safety.limit_tolerance_rad
        if np.any(state.q < POS_LOWER - tol) or np.any(state.q > POS_UPPER + tol):
            faults.add(Fault.JOINT_LIMIT)
        up = mat_from_quat(state.imu_quat)[2, 2]  # cos of the pelvis tilt
        if np.arccos(np.clip(up, -1, 1)) > self.cfg.safety.fall_tilt_rad:
            faults.add(Fault.FALL)
        if state.base_pos_m is not None and state.base_pos_m[2] < self.cfg.safety.fall_height_m:
            faults.add(Fault.FALL)
        return faults

    def tick(
        self, state: RobotState | None, stamp_ns: int | None = None
    ) -> tuple[JointCommand | None, TickInfo]:
        """One control tick.

        Args:
            state: The newest robot state, or None when it is missing/stale.
            stamp_ns: Stamp of the command (default: now); also the clock that reference
                stamps are checked against.
        """
        t0 = time.perf_counter()
        stamp_ns = now_ns() if stamp_ns is None else stamp_ns
        new = self._drain(stamp_ns)
        self._ticks_without_ref = 0 if new else self._ticks_without_ref + 1
        faults = self.faults_of(state)
        target = self.window.target()
        mode = self.safety.mode
        q_track = None
        kp, kd = self.tracker.kp, self.tracker.kd
        policy_s = arm_s = 0.0
        state_ok = state is not None and not (faults & {Fault.STATE_STALE, Fault.NONFINITE})
        run_tracker = (
            state_ok
            and target is not None
            and (
                mode in (Mode.RAMP, Mode.ACTIVE, Mode.HOLD) or (mode is Mode.DAMPING and not faults)
            )
        )
        if run_tracker and mode is Mode.DAMPING and not self._was_running:
            self.tracker.reset()
        if run_tracker:
            assert state is not None and target is not None  # run_tracker checked both
            tgt = target.held() if Fault.REFERENCE_STALE in faults else target
            tgt = self._start_blend(tgt, state, mode)
            if self.cfg.drift.enabled:
                tgt = self.drift(tgt, state)
            elif self.arm is not None:
                self.drift.update_gates(tgt)  # the arm correction's weight follows them
            plan = None
            if self.arm is not None:
                t_arm = time.perf_counter()
                w = 1.0 - self.drift.speed_gate if self.cfg.arm.off_while_walking else 1.0
                plan = self.arm.plan(state, tgt, w)
                if plan is not None:
                    tgt = self.arm.reference(tgt, plan)
                arm_s = time.perf_counter() - t_arm
            try:
                q_track = self.tracker.step(state, tgt)
            except Exception:  # noqa: BLE001 - a failing tracker is a fault, not a crash
                q_track = None
                faults.add(Fault.NONFINITE)
            policy_s = self.tracker.last_inference_s
            if plan is not None and q_track is not None:
                assert self.arm is not None  # a plan comes from the arm correction
                q_track, kp, kd = self.arm.apply(q_track, kp, kd, plan)
        self._was_running = run_tracker and mode is not Mode.DAMPING
        out = self.safety.update(
            faults,
            q_track,
            None if state is None else np.asarray(state.q),
            kp,
            kd,
            inputs_ready=state_ok and target is not None,
        )
        if self.safety.mode is Mode.DAMPING:
            self._was_running = False
        for f in out.faults:
            self.counters.faults[f.value] = self.counters.faults.get(f.value, 0) + 1
        info = TickInfo(
            out.mode,
            out.faults,
            policy_s=policy_s,
            reference_age_ticks=self._ticks_without_ref,
            drift_gate=self.drift.gate,
            drift_yaw_gate=self.drift.yaw_gate,
            arm_s=arm_s,
        )
        if state is not None and target is not None:
            info.joint_error_rad = float(np.mean(np.abs(np.asarray(state.q) - target.joint_pos)))
            if state.base_pos_m is not None and state.base_quat is not None:
                info.root_error_m = float(
                    np.linalg.norm(target.root_pos_m[:2] - state.base_pos_m[:2])
                )
                info.yaw_error_rad = float(
                    abs(
                        wrap_angle(
                            rpy_from_quat(target.root_quat)[2] - rpy_from_quat(state.base_quat)[2]
                        )
                    )
                )
        cmd = None
        if out.q_des is not None:
            cmd = JointCommand(
                stamp_ns=stamp_ns,
                source=self.source,
                q_des=out.q_des,
                kp=out.kp,
                kd=out.kd,
                mode=out.mode.value,
            )
            self.counters.commands += 1
        info.compute_s = time.perf_counter() - t0
        return cmd, info


@dataclass
class LockstepResult:
    """Figures of an offline run."""

    ticks: int
    fell: bool
    modes: list[str]
    joint_error_rad: np.ndarray
    root_error_m: np.ndarray
    yaw_error_rad: np.ndarray
    base_height_m: np.ndarray
    tick_s: np.ndarray
    policy_s: np.ndarray

    def summary(self) -> dict:
        def m(a: np.ndarray) -> float:
            a = a[np.isfinite(a)]
            return float(a.mean()) if a.size else float("nan")

        def last(a: np.ndarray) -> float:
            a = a[np.isfinite(a)]
            return float(a[-1]) if a.size else float("nan")

        return {
            "ticks": self.ticks,
            "fell": self.fell,
            "final_mode": self.modes[-1] if self.modes else "",
            "mean_joint_error_rad": m(self.joint_error_rad),
            "mean_root_error_m": m(self.root_error_m),
            "final_root_error_m": last(self.root_error_m),
            "max_root_error_m": float(np.nanmax(self.root_error_m))
            if np.isfinite(self.root_error_m).any()
            else float("nan"),
            "final_yaw_error_rad": last(self.yaw_error_rad),
            "min_base_height_m": float(self.base_height_m.min())
            if self.base_height_m.size
            else float("nan"),
            "tick_ms_mean": float(self.tick_s.mean() * 1e3) if self.tick_s.size else 0.0,
            "policy_ms_mean": float(self.policy_s.mean() * 1e3) if self.policy_s.size else 0.0,
        }


LOCKSTEP_T0_NS = 10**9  # the lockstep clock at t = 0 [ns]


def run_lockstep(
    robot,
    reference_at: Callable[[float], Reference | None],
    duration_s: float,
    cfg: ControllerConfig,
    core: ControllerCore | None = None,
    on_tick: Callable[[int, JointCommand | None, TickInfo], None] | None = None,
    t0_ns: int = LOCKSTEP_T0_NS,
) -> LockstepResult:
    """Run controller and a lockstep sim together for ``duration_s`` of sim time.

    Args:
        robot: A connected :class:`~services.robot.mujoco_sim.MujocoSimRobot` in lockstep mode.
        reference_at: Reference to deliver at sim time t [s] (None: deliver nothing).
        duration_s: Sim time to run [s].
        cfg: Controller configuration.
        core: An existing core (default: built from ``cfg``).
        on_tick: Called after every tick (fault injection, logging).
        t0_ns: The lockstep clock at t = 0 [ns]: tick k is stamped (and checks reference
            stamps against) t0_ns + k·dt, so references are stamped t0_ns + t·1e9.
    """
    core = core or ControllerCore(cfg)
    n = int(round(duration_s / cfg.dt_s))
    rec = {k: [] for k in ("j", "r", "y", "h", "t", "p")}
    modes: list[str] = []
    fell = False
    for k in range(n):
        t = k * cfg.dt_s
        ref = reference_at(t)
        if ref is not None:
            core.push_reference(ref)
        state = robot.read_state()
        tw = time.perf_counter()
        cmd, info = core.tick(state, stamp_ns=t0_ns + int(t * 1e9))
        rec["t"].append(time.perf_counter() - tw)
        if cmd is not None:
            robot.send_command(cmd)
        robot.advance(cfg.dt_s)
        if on_tick is not None:
            on_tick(k, cmd, info)
        modes.append(info.mode.value)
        rec["j"].append(info.joint_error_rad)
        rec["r"].append(info.root_error_m)
        rec["y"].append(info.yaw_error_rad)
        rec["h"].append(float(state.base_pos_m[2]) if state.base_pos_m is not None else np.nan)
        rec["p"].append(info.policy_s)
        fell = fell or Fault.FALL in info.faults
    a = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    return LockstepResult(n, fell, modes, a["j"], a["r"], a["y"], a["h"], a["t"], a["p"])
