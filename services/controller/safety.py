"""The controller's safety state machine: damping → ramp → active → hold → damping.

Every command leaves through :meth:`SafetySupervisor.update`, which is the only place
q_des is produced: whatever the tracker or the reference did, q_des is finite, inside
the joint limits, and moves at most ``max_step_rad`` per tick from the last command.

- **damping**: kp = 0, kd = ``damping_kd``; the robot sags softly. At start-up nothing
  is sent until the first ramp (the robot stays in its own start mode: the gantry, or
  the simulator's initial hold), unless ``publish_before_start``.
- **ramp**: q_des blends from where the joints were to the tracker's output over
  ``ramp_s``; then **active**.
- **hold**: any fault (stale reference, stale or non-finite robot state, non-finite
  tracker output, joint limit violation, fall) moves ramp/active to hold: the last pose
  is held with the tracker's gains (the loop keeps the tracker balancing on the frozen
  reference when only the reference is stale). A hold lasts as long as the tracker keeps
  balancing the robot: a tick is *balanced* when the tracker ran on a fresh state, only the
  reference is stale, and no unrecoverable fault was seen in this hold. After
  ``hold_timeout_s`` of consecutive unbalanced ticks → damping. So a lost operator or a
  cut link to the reference's host leaves the robot standing on its held reference, while
  a lost robot state, a fall or a bad tracker output damps.
  A stale reference or a stale robot state that comes back ramps back to active (over
  ``recover_ramp_s``); other faults do not recover by themselves.
  A tick on which the tracker could not run *because* an input was stale is that
  fault, not a non-finite output: a 60 ms bus stall must not latch the robot into
  damping.
- Damping entered from a fault is latched until :meth:`SafetySupervisor.rearm`.
- An operator's e-stop (:meth:`SafetySupervisor.estop`) goes to damping from any mode,
  latched, and damping commands are sent from then on (a live sender for the robot
  bridge's guard); :meth:`SafetySupervisor.rearm` clears it, and the robot ramps back in
  through the normal start (``start_ticks`` of fresh inputs, then ``ramp_s``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from common.errors import ConfigError
from common.g1 import NUM_JOINTS, POS_LOWER, POS_UPPER

__all__ = ["Fault", "Mode", "SafetyConfig", "SafetyOutput", "SafetySupervisor", "RECOVERABLE"]


class Mode(StrEnum):
    DAMPING = "damping"
    RAMP = "ramp"
    ACTIVE = "active"
    HOLD = "hold"


class Fault(StrEnum):
    REFERENCE_STALE = "reference_stale"
    STATE_STALE = "state_stale"
    NONFINITE = "nonfinite"
    JOINT_LIMIT = "joint_limit"
    FALL = "fall"


#: Faults after which the controller may ramp back to active by itself: a late input
#: leaves the robot on its last PD target (a real G1's drivers, the sim alike), which is
#: safe for the hold timeout; the tracker resumes when the input is fresh again.
RECOVERABLE = frozenset({Fault.REFERENCE_STALE, Fault.STATE_STALE})


@dataclass(frozen=True)
class SafetyConfig:
    """Limits and timings of the safety state machine.

    Attributes:
        stale_reference_ticks: Ticks without a new reference that make it stale (N).
        stale_state_s: Robot state older than this is stale [s].
        hold_timeout_s: Consecutive unbalanced time in hold before damping [s] (module
            docstring: a hold on a stale reference alone, the tracker balancing, does not
            time out).
        ramp_s: Duration of the ramp into active [s].
        max_step_rad: Largest change of any q_des between two ticks [rad].
        limit_margin_rad: q_des is kept this far inside the position limits [rad].
        limit_tolerance_rad: A measured joint this far beyond its limit is a fault [rad].
        fall_tilt_rad: Pelvis tilt from upright that counts as a fall [rad].
        fall_height_m: Base height below which the robot has fallen (needs a base pose) [m].
        damping_kd: Joint damping in damping mode [N m s/rad].
        auto_start: Ramp in once state and reference have been fresh for ``start_ticks``.
        start_ticks: Consecutive fault-free ticks with fresh inputs before the first ramp
            (a stream that has just appeared, or flickers, does not start the robot).
        recover_ticks: Fault-free ticks before a recoverable hold ramps back.
        recover_ramp_s: Duration of the ramp back to active after a recoverable hold [s]
            (short: the tracker kept balancing, or the hold was a few ticks).
        publish_before_start: Send damping commands before the first ramp.
    """

    stale_reference_ticks: int = 3
    stale_state_s: float = 0.06
    hold_timeout_s: float = 2.0
    ramp_s: float = 1.0
    max_step_rad: float = 0.5
    limit_margin_rad: float = 0.0
    limit_tolerance_rad: float = 0.2
    fall_tilt_rad: float = 1.0
    fall_height_m: float = 0.3
    damping_kd: float = 2.0
    auto_start: bool = True
    start_ticks: int = 5
    recover_ticks: int = 5
    recover_ramp_s: float = 0.2
    publish_before_start: bool = False

    def __post_init__(self) -> None:
        if (
            self.stale_reference_ticks < 1
            or self.max_step_rad <= 0
            or self.ramp_s < 0
            or self.hold_timeout_s < 0
            or self.recover_ramp_s < 0
            or self.start_ticks < 1
            or self.recover_ticks < 1
        ):
            raise ConfigError(
                "stale_reference_ticks >= 1, start_ticks >= 1, recover_ticks >= 1, max_step_rad >"
                " 0, ramp_s >= 0, recover_ramp_s >= 0 and hold_timeout_s >= 0 are required"
            )


@dataclass(frozen=True)
class SafetyOutput:
    """What to send this tick; ``q_des`` None means send nothing."""

    mode: Mode
    q_des: np.ndarray | None
    kp: np.ndarray
    kd: np.ndarray
    faults: frozenset[Fault]


class SafetySupervisor:
    """The state machine; call :meth:`update` once per tick.

    Args:
        config: Limits and timings.
        dt_s: Control period [s].
        lower, upper: Joint position limits, SDK order [rad].
    """

    def __init__(
        self,
        config: SafetyConfig = SafetyConfig(),
        dt_s: float = 0.02,
        lower: np.ndarray = POS_LOWER,
        upper: np.ndarray = POS_UPPER,
    ):
        self.cfg = config
        self.dt_s = dt_s
        self.lower = np.asarray(lower, float) + config.limit_margin_rad
        self.upper = np.asarray(upper, float) - config.limit_margin_rad
        if np.any(self.lower > self.upper):
            raise ConfigError("limit_margin_rad leaves an empty joint range")
        self.mode = Mode.DAMPING
        self.started = False
        self.latched = False
        self.estopped = False
        self.last_q_des: np.ndarray | None = None
        self.hold_faults: frozenset[Fault] = frozenset()
        self.transitions: list[tuple[int, Mode, Mode, str]] = []
        self.tick = 0
        self._alpha = 0.0
        self._ramp_ticks = 0
        self._ramp_from: np.ndarray | None = None
        self._ramp_s = config.ramp_s
        self._clear_ticks = 0
        self._unbalanced_ticks = 0
        self._ready_ticks = 0

    # ------------------------------------------------------------------ helpers
    def rearm(self) -> None:
        """Allow a ramp out of a latched damping (a fault's or an e-stop's)."""
        self.latched = False
        self.estopped = False
        self._ready_ticks = 0

    def estop(self, why: str = "estop") -> None:
        """Damping now, latched until :meth:`rearm`; damping commands are sent meanwhile."""
        self.latched = True
        self.estopped = True
        self.started = True
        self._go(Mode.DAMPING, why)

    def _go(self, mode: Mode, why: str) -> None:
        if mode != self.mode:
            self.transitions.append((self.tick, self.mode, mode, why))
            self.mode = mode

    def clamp(self, q: np.ndarray | None, q_meas: np.ndarray | None) -> np.ndarray:
        """Finite, inside the limits, and within ``max_step_rad`` of the last command.

        A None or misshapen ``q`` (no target) holds the previous command.
        """
        q = np.array(q, dtype=float).reshape(-1)
        if q.shape != (NUM_JOINTS,):
            q = np.full(NUM_JOINTS, np.nan)
        prev = self.last_q_des
        if prev is None:
            prev = (
                np.clip(q_meas, self.lower, self.upper)
                if q_meas is not None and np.all(np.isfinite(q_meas))
                else np.clip(np.zeros(NUM_JOINTS), self.lower, self.upper)
            )
        q = np.where(np.isfinite(q), q, prev)
        q = np.clip(q, self.lower, self.upper)
        step = self.cfg.max_step_rad
        q = np.clip(q, prev - step, prev + step)
        return np.clip(q, self.lower, self.upper)

    # ------------------------------------------------------------------ the machine
    def update(
        self,
        faults: set[Fault] | frozenset[Fault],
        q_track: np.ndarray | None,
        q_meas: np.ndarray | None,
        kp: np.ndarray,
        kd: np.ndarray,
        inputs_ready: bool = True,
    ) -> SafetyOutput:
        """Advance one tick.

        Args:
            faults: What is wrong this tick.
            q_track: The tracker's q_des (None when it did not run).
            q_meas: Measured joint angles (None when the state is missing).
            kp, kd: The tracker's gains.
            inputs_ready: Fresh state and reference exist (needed to start a ramp).
        """
        self.tick += 1
        faults = frozenset(faults)
        if q_track is not None:
            q_track = np.asarray(q_track, dtype=float)
        if q_track is not None and (
            q_track.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q_track))
        ):
            faults |= {Fault.NONFINITE}
            q_track = None
        if q_track is None and self.mode in (Mode.RAMP, Mode.ACTIVE) and not faults:
            faults |= {
                Fault.NONFINITE
            }  # the tracker produced no target, and no stale input explains it
        kp = np.asarray(kp, float)
        kd = np.asarray(kd, float)
        if self.mode in (Mode.RAMP, Mode.ACTIVE) and faults:
            self.hold_faults = faults
            self._clear_ticks = 0
            self._unbalanced_ticks = 0
            self._go(Mode.HOLD, ",".join(sorted(f.value for f in faults)))
        elif self.mode is Mode.HOLD:
            if faults:
                self.hold_faults |= faults
                self._clear_ticks = 0
            else:
                self._clear_ticks += 1
            balanced = (
                q_track is not None
                and faults <= {Fault.REFERENCE_STALE}
                and self.hold_faults <= RECOVERABLE
            )
            self._unbalanced_ticks = 0 if balanced else self._unbalanced_ticks + 1
            if self._unbalanced_ticks * self.dt_s >= self.cfg.hold_timeout_s:
                self.latched = True
                self._go(Mode.DAMPING, "hold timeout")
            elif (
                not faults
                and self.hold_faults <= RECOVERABLE
                and self._clear_ticks >= self.cfg.recover_ticks
                and q_track is not None
            ):
                self._start_ramp("recovered", self.cfg.recover_ramp_s)
        elif self.mode is Mode.DAMPING:
            ready = not faults and inputs_ready and q_track is not None and q_meas is not None
            self._ready_ticks = self._ready_ticks + 1 if ready else 0
            if (
                self.cfg.auto_start
                and not self.latched
                and self._ready_ticks >= self.cfg.start_ticks
            ):
                self.started = True
                self._start_ramp("start", self.cfg.ramp_s)

        if self.mode is Mode.RAMP:
            if self._ramp_from is None:
                self._ramp_from = (
                    self.last_q_des if self.last_q_des is not None else np.asarray(q_meas, float)
                )
            self._ramp_ticks += 1
            n_ramp = max(1, int(round(self._ramp_s / self.dt_s)))
            self._alpha = min(1.0, self._ramp_ticks / n_ramp)
            target = (1 - self._alpha) * self._ramp_from + self._alpha * np.asarray(q_track, float)
            out = self._emit(target, q_meas, kp, kd, faults)
            if self._alpha >= 1.0:
                self._go(Mode.ACTIVE, "ramp done")
            return out
        if self.mode is Mode.ACTIVE:
            return self._emit(q_track, q_meas, kp, kd, faults)
        if self.mode is Mode.HOLD:
            use_tracker = q_track is not None and faults <= RECOVERABLE
            target = q_track if use_tracker else self.last_q_des
            return self._emit(target if target is not None else q_meas, q_meas, kp, kd, faults)
        # DAMPING
        if not self.started and not self.cfg.publish_before_start:
            return SafetyOutput(
                Mode.DAMPING, None, np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS), faults
            )
        target = q_meas if q_meas is not None else self.last_q_des
        return self._emit(
            target if target is not None else np.zeros(NUM_JOINTS),
            q_meas,
            np.zeros(NUM_JOINTS),
            np.full(NUM_JOINTS, self.cfg.damping_kd),
            faults,
        )

    def _start_ramp(self, why: str, ramp_s: float) -> None:
        self._ramp_s = ramp_s
        self._ready_ticks = 0
        self._alpha = 0.0
        self._ramp_ticks = 0
        self._ramp_from = None
        self._go(Mode.RAMP, why)

    def _emit(
        self,
        target: np.ndarray | None,
        q_meas: np.ndarray | None,
        kp: np.ndarray,
        kd: np.ndarray,
        faults: frozenset[Fault],
    ) -> SafetyOutput:
        q = self.clamp(target, q_meas)
        self.last_q_des = q
        kp = np.where(np.isfinite(kp), np.clip(kp, 0, None), 0.0)
        kd = np.where(np.isfinite(kd), np.clip(kd, 0, None), self.cfg.damping_kd)
        return SafetyOutput(self.mode, q, kp, kd, faults)
