"""The robot bridge process: JointCommand in, RobotState out, on the bus.

The simulated G1 runs in realtime mode (its own physics thread paced to the wall clock);
this loop publishes its state at ``state_rate_hz`` with absolute deadlines, applies
every command the moment it arrives (Zenoh callback), and publishes a heartbeat with the
sim's real-time factor and counters. The real G1 (``backend="unitree"``) plugs in the
same way.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.lifecycle import stop_on_signals
from common.messages import JointCommand, now_ns
from common.realtime import set_rt_priority
from common.topics import JOINT_COMMAND, ROBOT_STATE
from services.robot.base import make_robot
from services.robot.mujoco_sim import SimConfig

__all__ = ["RobotServiceConfig", "run"]


@dataclass(frozen=True)
class RobotServiceConfig:
    """The robot bridge.

    Attributes:
        backend: Registered robot backend (``mujoco``, ``unitree``).
        sim: Simulator settings (``mujoco`` only; the mode is forced to realtime).
        state_rate_hz: RobotState publish rate [Hz].
        bus: How to reach the bus.
        duration_s: Stop after this long [s]; None runs until SIGINT/SIGTERM.
        service: Service name.
        rt_priority: SCHED_FIFO priority of the bridge (1-99; 0 leaves the default
            scheduler), set before the sim's physics thread and the Zenoh threads start so
            that they inherit it. Below the controller's: the sim must keep real time, the
            controller must keep its deadlines. Needs CAP_SYS_NICE/root; without it a
            warning is printed and the bridge runs at normal priority.
    """

    backend: str = "mujoco"
    sim: SimConfig = field(default_factory=lambda: SimConfig(mode="realtime"))
    state_rate_hz: float = 200.0
    bus: BusConfig = field(default_factory=BusConfig)
    duration_s: float | None = None
    service: str = "robot"
    rt_priority: int = 0


def _p99(values) -> float:
    v = list(values)  # a copy: the command callback appends from Zenoh's thread
    return float(np.percentile(v, 99)) if v else 0.0


def run(cfg: RobotServiceConfig, stop: threading.Event | None = None) -> dict:
    """Run the bridge until ``stop`` is set, ``duration_s`` passes or a signal arrives."""
    if cfg.state_rate_hz <= 0:
        raise ConfigError(f"state_rate_hz must be > 0, got {cfg.state_rate_hz}")
    stop = stop_on_signals(stop)
    set_rt_priority(cfg.rt_priority, "robot")  # before any thread starts: they inherit it
    kwargs = {"config": replace(cfg.sim, mode="realtime")} if cfg.backend == "mujoco" else {}
    robot = make_robot(cfg.backend, **kwargs)
    counts = {"commands": 0, "states": 0, "command_errors": 0}
    last_mode = {"mode": "none"}
    latency_ms: collections.deque[float] = collections.deque(maxlen=3000)  # command stamp → applied

    with robot, Bus(cfg.bus, cfg.service) as bus:
        def on_command(cmd: JointCommand) -> None:
            robot.send_command(cmd)
            latency_ms.append((now_ns() - cmd.stamp_ns) * 1e-6)
            counts["commands"] += 1
            last_mode["mode"] = cmd.mode

        bus.subscriber(JOINT_COMMAND, callback=on_command)
        pub = bus.publisher(ROBOT_STATE)
        dt = 1.0 / cfg.state_rate_hz
        t_end = None if cfg.duration_s is None else time.perf_counter() + cfg.duration_s
        next_t = time.perf_counter()
        lat_p99 = 0.0
        while not stop.is_set() and (t_end is None or time.perf_counter() < t_end):
            pub.put(robot.read_state())
            counts["states"] += 1
            info = {"commands": counts["commands"], "command_mode": last_mode["mode"]}
            if hasattr(robot, "real_time_factor"):
                info["sim_rtf"] = robot.real_time_factor()
                info["sim_time_s"] = robot.sim_time_s
            if counts["states"] % 100 == 1:
                lat_p99 = _p99(latency_ms)
            bus.heartbeat("running", rates_hz={"state": pub.rate.rate_hz()}, info=info,
                          latencies_ms={"command_p99": lat_p99})
            next_t += dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                next_t = time.perf_counter()
        result = dict(counts)
        if latency_ms:
            result["command_latency_p50_ms"] = float(np.percentile(list(latency_ms), 50))
            result["command_latency_p99_ms"] = _p99(latency_ms)
        if hasattr(robot, "real_time_factor"):
            result["sim_rtf"] = robot.real_time_factor()
        bus.heartbeat("stopped", force=True, info=result)
    return result
