"""The controller as a bus service: Reference + RobotState in, JointCommand out, 50 Hz.

The loop keeps absolute deadlines (:class:`~common.realtime.Ticker`); references
arrive by Zenoh callback into the core's inbox, the robot state is read with a max age
(stale → None → the safety machine holds) through a :class:`StateGate`
that takes only the robot bridge's fresh, in-sequence states (a replayed or foreign
state is counted, never used). Operator e-stops and re-arms
(``safety/command``, queued) go into the core's safety inbox and apply at the next tick.
The heartbeat carries the safety state, ``info.estop``, tracking error, root drift, tick
timing and the counts of rejected references by error class (decode errors and the
core's stamp/order rejections).
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from common.bus import Bus
from common.lifecycle import stop_on_signals
from common.realtime import Ticker, set_rt_priority
from common.topics import HEARTBEAT, JOINT_COMMAND, REFERENCE, ROBOT_STATE, SAFETY
from services.controller.config import ControllerConfig
from services.controller.loop import ControllerCore, StateGate

__all__ = ["run"]


def run(cfg: ControllerConfig, stop: threading.Event | None = None) -> dict:
    """Run the controller until ``stop``, ``duration_s`` or SIGINT/SIGTERM.

    Args:
        cfg: The controller configuration.
        stop: Set to stop the loop (tests, embedding).

    Returns:
        Summary figures of the run (also sent in the last heartbeat).
    """
    stop = stop_on_signals(stop)
    core = ControllerCore(cfg)
    set_rt_priority(cfg.rt_priority, "controller")
    log = open(cfg.log_path, "w") if cfg.log_path else None  # noqa: SIM115 - closed below
    joint_err: list[float] = []
    root_err: list[float] = []
    compute: list[float] = []
    policy: list[float] = []
    try:
        with Bus(cfg.bus, cfg.service) as bus:
            ref_sub = bus.subscriber(REFERENCE, callback=core.push_reference)
            states = StateGate(cfg.robot_source, cfg.reference_limits)
            state_sub = bus.subscriber(ROBOT_STATE, callback=states.push)
            bus.subscriber(SAFETY, callback=core.push_safety)
            bus.subscriber(HEARTBEAT, callback=core.push_bridge_heartbeat, service=cfg.robot_source)
            pub = bus.publisher(JOINT_COMMAND)
            ticker = Ticker(cfg.dt_s)
            t_end = None if cfg.duration_s is None else time.perf_counter() + cfg.duration_s
            k = 0
            rest_ms = 0.0  # the previous tick's work after the core (publish, log, heartbeat) [ms]
            while not stop.is_set() and (t_end is None or time.perf_counter() < t_end):
                woke = ticker.wait()
                late_ms = (woke - ticker.next) * 1e3
                state = states.latest(cfg.safety.stale_state_s)
                cmd, info = core.tick(state)
                t_core = time.perf_counter()
                if cmd is not None:
                    pub.put(cmd)
                k += 1
                compute.append(info.compute_s)
                if info.policy_s:
                    policy.append(info.policy_s)
                if np.isfinite(info.joint_error_rad) and info.mode.value == "active":
                    joint_err.append(info.joint_error_rad)
                if np.isfinite(info.root_error_m) and info.mode.value == "active":
                    root_err.append(info.root_error_m)
                if log is not None:
                    log.write(
                        json.dumps(
                            {
                                "k": k,
                                "t": woke,
                                "mode": info.mode.value,
                                "faults": sorted(f.value for f in info.faults),
                                "joint_err": info.joint_error_rad,
                                "root_err": info.root_error_m,
                                "yaw_err": info.yaw_error_rad,
                                "compute_ms": info.compute_s * 1e3,
                                "policy_ms": info.policy_s * 1e3,
                                "ref_age_ticks": info.reference_age_ticks,
                                "base_z": float(state.base_pos_m[2])
                                if state is not None and state.base_pos_m is not None
                                else None,
                                "state_seq": state.seq if state is not None else None,
                                "state_age_ms": states.age_s() * 1e3,
                                "ref_age_ms": ref_sub.age_s() * 1e3,
                                "drift_gate": round(info.drift_gate, 3),
                                "drift_yaw_gate": round(info.drift_yaw_gate, 3),
                                "late_ms": late_ms,
                                "prev_rest_ms": rest_ms,
                            }
                        )
                        + "\n"
                    )
                bus.heartbeat(
                    info.mode.value,
                    period_s=cfg.heartbeat_period_s,
                    rates_hz={
                        "reference": ref_sub.rate.rate_hz(),
                        "state": state_sub.rate.rate_hz(),
                        "command": pub.rate.rate_hz(),
                    },
                    latencies_ms={
                        "tick_jitter_p99": ticker.jitter_ms(99),
                        "compute_mean": float(np.mean(compute[-100:]) * 1e3),
                        "policy_mean": float(np.mean(policy[-100:]) * 1e3) if policy else 0.0,
                    },
                    errors={
                        **core.counters.faults,
                        **core.counters.rejected,
                        **states.rejected,
                        "overrun": ticker.overruns,
                    },
                    last_error=core.counters.last_rejection or states.last_rejection,
                    info={
                        "joint_error_rad": info.joint_error_rad,
                        "root_error_m": info.root_error_m,
                        "yaw_error_rad": info.yaw_error_rad,
                        "reference_age_ticks": info.reference_age_ticks,
                        "faults": ",".join(sorted(f.value for f in info.faults)),
                        "references": core.counters.references,
                        "commands": core.counters.commands,
                        "rejected_references": sum(ref_sub.errors.snapshot().values())
                        + sum(core.counters.rejected.values()),
                        "estop": core.safety.estopped,
                        "velocity_clipped": core.window.clipped,
                    },
                )
                rest_ms = (time.perf_counter() - t_core) * 1e3
            summary = {
                "ticks": k,
                "final_mode": core.safety.mode.value,
                "estop": core.safety.estopped,
                "transitions": [
                    (t, a.value, b.value, why) for t, a, b, why in core.safety.transitions
                ],
                "jitter_p99_ms": ticker.jitter_ms(99),
                "overruns": ticker.overruns,
                "compute_ms_mean": float(np.mean(compute) * 1e3) if compute else 0.0,
                "policy_ms_mean": float(np.mean(policy) * 1e3) if policy else 0.0,
                "mean_joint_error_rad": float(np.mean(joint_err)) if joint_err else float("nan"),
                "mean_root_error_m": float(np.mean(root_err)) if root_err else float("nan"),
                "final_root_error_m": root_err[-1] if root_err else float("nan"),
                "rejected_references": {**ref_sub.errors.snapshot(), **core.counters.rejected},
                "rejected_states": {**state_sub.errors.snapshot(), **states.rejected},
                "faults": dict(core.counters.faults),
            }
            bus.heartbeat(
                core.safety.mode.value,
                force=True,
                info={k2: v for k2, v in summary.items() if isinstance(v, (int, float, str))},
            )
    finally:
        if log is not None:
            log.close()
    return summary
