"""A dead controller under ``bifrost up sim``, and the standby.

The ``sim`` profile runs under supervisord in a temporary run directory (router,
simulated operator, SKR, MuJoCo G1 bridge, TWIST2 controller, recorder, status). Once
the controller has been active for ``--settle-s``, per case:

- ``sigkill``: ``kill -9`` of the controller; supervisord restarts it.
- ``sigstop``: SIGSTOP of the controller for ``--stop-s``, then SIGCONT.

A monitor on the bus records the pelvis height (RobotState, 200 Hz) and the heartbeats
of the bridge and the controller. Per case it prints: the bridge's takeover time (last
accepted controller command → standby engaged, ``info.takeover_ms``, also in 50 Hz
ticks), whether the standby drove the robot, when the controller was active again with
the bridge applying its commands, and the lowest pelvis height from the fault until
then and in the ``--after-s`` after (the sim profile's operator crouches to ~0.49 m; a
pelvis below 0.30 m is a fall).

``--no-standby`` adds a case where the bridge and the controller run in this process
with the standby disabled: the controller is stopped and the bridge must damp after its
command timeout (``info.damping``; the G1 then sags to the floor).

Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.harness import free_port, router
from bifrost_cli.supervisor import down, up
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.messages import Heartbeat
from common.topics import HEARTBEAT, ROBOT_STATE
from services.capture import synthetic
from services.controller import ControllerConfig
from services.controller.service import run as run_controller
from services.robot.mujoco_sim import SimConfig
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot
from services.robot.standby import StandbyConfig

TICK_MS = 20.0  # the controller's (and the standby's) period
FALL_M = 0.30  # pelvis below this is a fall (the simulated operator's crouch takes it to ~0.49 m)


class Monitor:
    """Pelvis heights and the newest heartbeats of the bridge and the controller."""

    def __init__(self, bus_cfg: BusConfig, connect_timeout_s: float = 30.0):
        deadline = time.monotonic() + connect_timeout_s
        while True:  # supervisord may still be starting the router
            try:
                self.bus = Bus(bus_cfg, "dead_controller_monitor")
                break
            except ConfigError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.lock = threading.Lock()
        self.z: list[tuple[float, float]] = []  # (monotonic, pelvis height [m])
        self.beats: dict[str, tuple[float, Heartbeat]] = {}
        self.standby_seen: list[
            float
        ] = []  # monotonic times of bridge heartbeats with standby True
        self.bus.subscriber(ROBOT_STATE, callback=self._on_state)
        for svc in ("robot", "controller"):
            self.bus.subscriber(HEARTBEAT, callback=self._on_beat, service=svc)

    def _on_state(self, s) -> None:
        if s.base_pos_m is not None:
            with self.lock:
                self.z.append((time.monotonic(), float(s.base_pos_m[2])))

    def _on_beat(self, hb: Heartbeat) -> None:
        now = time.monotonic()
        with self.lock:
            self.beats[hb.service] = (now, hb)
            if hb.service == "robot" and hb.info.get("standby"):
                self.standby_seen.append(now)

    def beat(self, service: str) -> tuple[float, Heartbeat | None]:
        """(monotonic receive time, heartbeat) of the newest heartbeat of ``service``;
        (0.0, None) before the first."""
        with self.lock:
            return self.beats.get(service, (0.0, None))

    def newest(self, service: str) -> Heartbeat:
        """The newest heartbeat of ``service``; SystemExit if none came yet."""
        hb = self.beat(service)[1]
        if hb is None:
            raise SystemExit(f"no heartbeat from the {service} yet")
        return hb

    def min_z(self, t0: float, t1: float) -> float:
        with self.lock:
            zs = [z for t, z in self.z if t0 <= t <= t1]
        return min(zs) if zs else float("nan")

    def wait(self, pred, timeout_s: float, period_s: float = 0.05) -> float | None:
        """Monotonic time at which ``pred()`` first held, None on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return time.monotonic()
            time.sleep(period_s)
        return None

    def controller_driving(self, pid: int | None = None) -> bool:
        """The controller is active (a new pid when given) and the bridge applies its commands."""
        (_, ctl), (tb, rob) = self.beat("controller"), self.beat("robot")
        return (
            ctl is not None
            and ctl.state == "active"
            and (pid is None or ctl.pid != pid)
            and rob is not None
            and rob.info.get("command_source") == "controller"
            and not rob.info.get("standby")
            and not rob.info.get("damping")
            and time.monotonic() - tb < 1.0
        )

    def close(self) -> None:
        self.bus.close()


def controller_pid(run) -> int:
    return {p["name"]: p["pid"] for p in run.processes()}["controller"]


def fault_case(
    mon: Monitor, run, how: str, stop_s: float, after_s: float, timeout_s: float
) -> dict:
    pid = controller_pid(run)
    takeovers0 = mon.newest("robot").info.get("command_timeouts", 0)
    t0 = time.monotonic()
    if how == "sigkill":
        os.kill(pid, signal.SIGKILL)
        back_pid = pid  # driving again = a new pid (supervisord's restart)
    else:
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stop_s)
        os.kill(pid, signal.SIGCONT)
        back_pid = None
    t_back = mon.wait(lambda: mon.controller_driving(back_pid), timeout_s)
    t_end = (t_back or time.monotonic()) + after_s
    time.sleep(max(0.0, t_end - time.monotonic()))
    rob = mon.newest("robot")
    standby_times = [t for t in mon.standby_seen if t >= t0]
    takeover_ms = rob.info.get("takeover_ms")
    row = {
        "case": how,
        "takeovers": rob.info.get("command_timeouts", 0) - takeovers0,
        "takeover_ms": takeover_ms,
        "takeover_ticks": None if takeover_ms is None else round(takeover_ms / TICK_MS, 1),
        "standby_seen_s": round(standby_times[-1] - standby_times[0], 2) if standby_times else 0.0,
        "controller_back_s": None if t_back is None else round(t_back - t0, 2),
        "min_pelvis_standby_m": round(mon.min_z(t0, t_back or t_end), 3),
        "min_pelvis_after_m": round(mon.min_z(t_back, t_end), 3) if t_back is not None else None,
        "standby_fault": rob.info.get("standby_fault", ""),
        "fell": mon.min_z(t0, t_end) < FALL_M,
    }
    print(
        f"  {how:8s} takeover {row['takeover_ms'] and round(row['takeover_ms'], 1)} ms"
        f" ({row['takeover_ticks']} ticks), standby seen for {row['standby_seen_s']} s, controller"
        f" driving again after {row['controller_back_s']} s, lowest pelvis"
        f" {row['min_pelvis_standby_m']} m until then and {row['min_pelvis_after_m']} m in the"
        f" {after_s:.0f} s after, fell {row['fell']}",
        flush=True,
    )
    return row


def no_standby_case(tmp: Path, run_s: float) -> dict:
    """Bridge with the standby disabled and a controller in this process; the controller stops."""
    with router() as endpoint:
        bus_cfg = BusConfig(robot_id="nostandby", connect=(endpoint,))
        stop_all, stop_ctl = threading.Event(), threading.Event()
        rcfg = RobotServiceConfig(
            bus=bus_cfg,
            robot=SimConfig(mode="realtime", table=False),
            standby=StandbyConfig(enabled=False),
        )
        threads = [
            threading.Thread(target=run_robot, args=(rcfg, stop_all)),
            threading.Thread(target=run_controller, args=(ControllerConfig(bus=bus_cfg), stop_ctl)),
            threading.Thread(
                target=lambda: synthetic.publish(
                    "stand", bus_cfg, duration_s=3600, loop=True, stop=stop_all
                )
            ),
        ]
        for t in threads:
            t.start()
        mon = Monitor(bus_cfg)
        try:
            t_active = mon.wait(lambda: mon.controller_driving(), 60)
            if t_active is None:
                raise SystemExit("no-standby case: the controller never became active")
            time.sleep(run_s)
            t0 = time.monotonic()
            stop_ctl.set()
            t_damp = mon.wait(lambda: bool(mon.newest("robot").info.get("damping")), 5)
            time.sleep(2.0)
            rob = mon.newest("robot")
            row = {
                "case": "no_standby",
                "damping_after_s": None if t_damp is None else round(t_damp - t0, 2),
                "takeover_ms": rob.info.get("takeover_ms"),
                "standby_fault": rob.info.get("standby_fault", ""),
                "min_pelvis_m": round(mon.min_z(t0, time.monotonic()), 3),
            }
            print(
                f"  no standby: bridge damping {row['damping_after_s']} s after the controller"
                " stopped (heartbeat-resolved; command timeout after"
                f" {row['takeover_ms'] and round(row['takeover_ms'], 1)} ms, standby fault"
                f" {row['standby_fault']!r}), lowest pelvis {row['min_pelvis_m']} m",
                flush=True,
            )
            return row
        finally:
            stop_ctl.set()
            stop_all.set()
            mon.close()
            for t in threads:
                t.join(10)


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    p.add_argument(
        "--settle-s",
        type=float,
        default=5.0,
        help="controller active this long before each fault [s]",
    )
    p.add_argument("--stop-s", type=float, default=5.0, help="SIGSTOP duration [s]")
    p.add_argument(
        "--after-s",
        type=float,
        default=5.0,
        help="watch this long after the controller is back [s]",
    )
    p.add_argument(
        "--timeout-s",
        type=float,
        default=30.0,
        help="give up waiting for the controller's return [s]",
    )
    p.add_argument(
        "--no-standby", action="store_true", help="also run the case with the standby disabled"
    )
    args = p.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="dead_controller_"))
    port, http = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = up(
        "sim",
        tmp / "run",
        overrides={
            "LISTEN": endpoint,
            "CONNECT": endpoint,
            "STATUS_PORT": str(http),
            "RECORDINGS": str(tmp / "recordings"),
        },
    )
    rows = []
    mon = None
    try:
        mon = Monitor(BusConfig(robot_id="g1", connect=(endpoint,)))
        print(f"bifrost up sim in {run.path}; waiting for the controller to drive", flush=True)
        if mon.wait(lambda: mon.controller_driving(), 120) is None:
            raise SystemExit("the controller never became active under `bifrost up sim`")
        for how in ("sigkill", "sigstop"):
            time.sleep(args.settle_s)
            rows.append(fault_case(mon, run, how, args.stop_s, args.after_s, args.timeout_s))
    finally:
        if mon is not None:
            mon.close()
        down(run.path)
    if args.no_standby:
        rows.append(no_standby_case(tmp, args.settle_s))
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(json.dumps({"cases": rows, "load": [round(x, 2) for x in load]}))


if __name__ == "__main__":
    main()
