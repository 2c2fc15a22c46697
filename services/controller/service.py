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

import threading
import time

from common.bus import Bus
from common.lifecycle import stop_on_signals
from common.realtime import Ticker, set_rt_priority
from common.topics import HEARTBEAT, JOINT_COMMAND, REFERENCE, ROBOT_STATE, SAFETY
from services.controller.config import ControllerConfig
from services.controller.loop import ControllerCore
from services.controller.metrics import ControllerMetrics
from tracking.reference import StateGate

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
    with Bus(cfg.bus, cfg.service) as bus:
        ref_sub = bus.subscriber(REFERENCE, callback=core.push_reference)
        states = StateGate(cfg.robot_source, cfg.reference_limits)
        state_sub = bus.subscriber(ROBOT_STATE, callback=states.push)
        bus.subscriber(SAFETY, callback=core.push_safety)
        bus.subscriber(HEARTBEAT, callback=core.push_bridge_heartbeat, service=cfg.robot_source)
        pub = bus.publisher(JOINT_COMMAND)
        ticker = Ticker(cfg.dt_s)
        metrics = ControllerMetrics(core, states, ticker, ref_sub, state_sub, pub, cfg.log_path)
        t_end = None if cfg.duration_s is None else time.perf_counter() + cfg.duration_s
        with metrics:
            while (t_end is None or time.perf_counter() < t_end) and ticker.wait(stop):
                state = states.latest(cfg.safety.stale_state_s)
                cmd, info = core.tick(state)
                t_core = time.perf_counter()
                if cmd is not None:
                    pub.put(cmd)
                metrics.add(info, state, t_core)
                bus.heartbeat(
                    info.mode.value, period_s=cfg.heartbeat_period_s, **metrics.heartbeat(info)
                )
                metrics.end_tick()
        summary = metrics.summary()
        bus.heartbeat(
            core.safety.mode.value,
            force=True,
            info={k: v for k, v in summary.items() if isinstance(v, (int, float, str))},
        )
    return summary
