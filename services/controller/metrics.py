"""The controller service's figures: its tick log, its heartbeat's fields, its run summary.

One :class:`ControllerMetrics` per run of the bus service. Its memory is bounded: the
run's means are running sums; the heartbeat's means are over the last ``window`` ticks.
"""

from __future__ import annotations

import collections
import json
import math
import time
from dataclasses import dataclass
from typing import Any

from common.bus import Publisher, Subscriber
from common.messages import RobotState
from common.realtime import Ticker
from services.controller.loop import ControllerCore, TickInfo
from tracking.reference import StateGate

__all__ = ["ControllerMetrics"]


@dataclass
class ControllerMetrics:
    """What the controller reports of its ticks; a context manager that closes the tick log.

    Per tick, after ``core.tick``: :meth:`add` (at ``t_core_s``, the end of the core's
    work), then the heartbeat with :meth:`heartbeat`, then :meth:`end_tick`, which takes
    the tick's work after the core (publish, log, heartbeat) for the next log line.

    Args:
        core: The controller core (its counters, safety state and reference window).
        states: The gate the robot states pass (its rejections and state age).
        ticker: The loop's ticker (wake-up time, lateness, jitter, overruns).
        references, robot_states: The subscribers of references and robot states.
        commands: The publisher of joint commands.
        log_path: A JSON-lines file that gets one line per tick; None for no log.
        window: Ticks over which the heartbeat's compute and policy means are taken.
    """

    core: ControllerCore
    states: StateGate
    ticker: Ticker
    references: Subscriber
    robot_states: Subscriber
    commands: Publisher
    log_path: str | None = None
    window: int = 100

    def __post_init__(self) -> None:
        self.ticks = 0
        self._recent_compute_s: collections.deque[float] = collections.deque(maxlen=self.window)
        self._recent_policy_s: collections.deque[float] = collections.deque(maxlen=self.window)
        self._sum: collections.defaultdict[str, float] = collections.defaultdict(float)
        self._count: collections.Counter[str] = collections.Counter()
        self._final_root_error_m = float("nan")
        self._t_core_s = 0.0
        self._rest_ms = 0.0  # the previous tick's work after the core [ms]
        self._log = open(self.log_path, "w") if self.log_path else None  # noqa: SIM115 - closed in __exit__

    def __enter__(self) -> ControllerMetrics:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._log is not None:
            self._log.close()

    def _mean(self, key: str, empty: float) -> float:
        return self._sum[key] / self._count[key] if self._count[key] else empty

    def _accumulate(self, key: str, x: float) -> None:
        self._sum[key] += x
        self._count[key] += 1

    def add(self, info: TickInfo, state: RobotState | None, t_core_s: float) -> None:
        """Count one tick of the core (``info``, from ``state``); write its tick-log line."""
        self.ticks += 1
        self._t_core_s = t_core_s
        self._recent_compute_s.append(info.compute_s)
        self._accumulate("compute_s", info.compute_s)
        if info.policy_s:
            self._recent_policy_s.append(info.policy_s)
            self._accumulate("policy_s", info.policy_s)
        if info.mode.value == "active":
            if math.isfinite(info.joint_error_rad):
                self._accumulate("joint_error_rad", info.joint_error_rad)
            if math.isfinite(info.root_error_m):
                self._accumulate("root_error_m", info.root_error_m)
                self._final_root_error_m = info.root_error_m
        if self._log is not None:
            self._log.write(json.dumps(self._log_line(info, state)) + "\n")

    def end_tick(self) -> None:
        """Mark the end of the tick's work after the core."""
        self._rest_ms = (time.perf_counter() - self._t_core_s) * 1e3

    def _log_line(self, info: TickInfo, state: RobotState | None) -> dict[str, Any]:
        base_z = None
        if state is not None and state.base_pos_m is not None:
            base_z = float(state.base_pos_m[2])
        return {
            "k": self.ticks,
            "t": self.ticker.woke,
            "mode": info.mode.value,
            "faults": sorted(f.value for f in info.faults),
            "joint_err": info.joint_error_rad,
            "root_err": info.root_error_m,
            "yaw_err": info.yaw_error_rad,
            "compute_ms": info.compute_s * 1e3,
            "policy_ms": info.policy_s * 1e3,
            "arm_ms": info.arm_s * 1e3,
            "ref_age_ticks": info.reference_age_ticks,
            "base_z": base_z,
            "state_seq": state.seq if state is not None else None,
            "state_age_ms": self.states.age_s() * 1e3,
            "ref_age_ms": self.references.age_s() * 1e3,
            "drift_gate": round(info.drift_gate, 3),
            "drift_yaw_gate": round(info.drift_yaw_gate, 3),
            "late_ms": (self.ticker.woke - self.ticker.next) * 1e3,
            "prev_rest_ms": self._rest_ms,
        }

    def heartbeat(self, info: TickInfo) -> dict[str, Any]:
        """The keyword arguments of this tick's ``Bus.heartbeat`` (all but state and period)."""
        core, recent_policy = self.core, self._recent_policy_s
        return {
            "rates_hz": {
                "reference": self.references.rate.rate_hz(),
                "state": self.robot_states.rate.rate_hz(),
                "command": self.commands.rate.rate_hz(),
            },
            "latencies_ms": {
                "tick_jitter_p99": self.ticker.jitter_ms(99),
                "compute_mean": sum(self._recent_compute_s) / len(self._recent_compute_s) * 1e3,
                "policy_mean": sum(recent_policy) / len(recent_policy) * 1e3
                if recent_policy
                else 0.0,
            },
            "errors": {
                **core.counters.faults,
                **core.counters.rejected,
                **self.states.rejected,
                "overrun": self.ticker.overruns,
                # ticks the arm correction (when enabled) skipped: a state without base pose
                **({"arm_no_base_pose": core.arm.skipped} if core.arm is not None else {}),
            },
            "last_error": core.counters.last_rejection or self.states.last_rejection,
            "info": {
                "joint_error_rad": info.joint_error_rad,
                "root_error_m": info.root_error_m,
                "yaw_error_rad": info.yaw_error_rad,
                "reference_age_ticks": info.reference_age_ticks,
                "faults": ",".join(sorted(f.value for f in info.faults)),
                "references": core.counters.references,
                "commands": core.counters.commands,
                "rejected_references": sum(self.references.errors.snapshot().values())
                + sum(core.counters.rejected.values()),
                "estop": core.safety.estopped,
                "velocity_clipped": core.window.clipped,
            },
        }

    def summary(self) -> dict[str, Any]:
        """Figures of the whole run (also sent in the last heartbeat)."""
        core, nan = self.core, float("nan")
        return {
            "ticks": self.ticks,
            "final_mode": core.safety.mode.value,
            "estop": core.safety.estopped,
            "transitions": [(t, a.value, b.value, why) for t, a, b, why in core.safety.transitions],
            "jitter_p99_ms": self.ticker.jitter_ms(99),
            "overruns": self.ticker.overruns,
            "compute_ms_mean": self._mean("compute_s", 0.0) * 1e3,
            "policy_ms_mean": self._mean("policy_s", 0.0) * 1e3,
            "mean_joint_error_rad": self._mean("joint_error_rad", nan),
            "mean_root_error_m": self._mean("root_error_m", nan),
            "final_root_error_m": self._final_root_error_m,
            "rejected_references": {**self.references.errors.snapshot(), **core.counters.rejected},
            "rejected_states": {**self.robot_states.errors.snapshot(), **self.states.rejected},
            "faults": dict(core.counters.faults),
        }
