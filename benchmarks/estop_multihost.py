"""E-stop across hosts with the controller stopped, and re-arm.

The multi-host layout of ``tests/test_multihost.py``: two network namespaces joined by a
veth pair. The robot host runs the router, the MuJoCo G1 bridge (on its gantry, so the
damped robot hangs instead of falling), the TWIST2 controller and a synthetic standing
reference. This script re-runs itself in the GPU host's namespace as the client, which:

1. waits until the controller drives the robot;
2. SIGSTOPs the controller (the bridge's standby takes over) and sends ``--estops``
   e-stops, each re-armed once the bridge confirmed it. Per e-stop: the bridge's
   ``info.estop_latency_ms`` (the SafetyCommand's stamp → the bridge's damping command
   applied; the namespaces share one clock), printed against the 2-state-period bound;
3. runs the real ``bifrost estop`` from the GPU host, SIGCONTs the controller (it sees
   the queued e-stops and latches damping), then runs ``bifrost rearm``: the controller
   must ramp back in (damping → ramp → active) and the bridge apply its commands again.
   Printed: the controller's modes after the re-arm, the time to active, the pelvis
   height while hanging and after the ramp.

Needs root (network namespaces). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import run_module, spawn, stop_processes
from common.bus import Bus, BusConfig
from common.messages import Heartbeat, SafetyCommand, now_ns
from common.topics import HEARTBEAT, ROBOT_STATE, SAFETY
from tests.test_multihost import CLIENT_CONFIG, PORT, ROBOT_IP, _netns_reason, safety_cli, two_hosts

STATE_RATE_HZ = 200.0


class Client:
    """The GPU host's view: heartbeats of the bridge and the controller, pelvis heights."""

    def __init__(self, endpoint: str):
        self.bus = Bus(BusConfig(connect=(endpoint,), config_file=CLIENT_CONFIG), "operator")
        self.safety = self.bus.publisher(SAFETY)
        self.lock = threading.Lock()
        self.beats: dict[str, tuple[float, Heartbeat]] = {}
        self.modes: list[tuple[float, str]] = []  # (monotonic, controller mode)
        self.z: list[tuple[float, float]] = []
        for svc in ("robot", "controller"):
            self.bus.subscriber(HEARTBEAT, callback=self._on_beat, service=svc)
        self.bus.subscriber(ROBOT_STATE, callback=self._on_state)

    def _on_beat(self, hb: Heartbeat) -> None:
        now = time.monotonic()
        with self.lock:
            self.beats[hb.service] = (now, hb)
            if hb.service == "controller":
                self.modes.append((now, hb.state))

    def _on_state(self, s) -> None:
        with self.lock:
            self.z.append((time.monotonic(), float(s.base_pos_m[2])))

    def beat(self, service: str, after: float = 0.0) -> Heartbeat | None:
        """The newest heartbeat of ``service`` if it came after ``after`` (monotonic), else None."""
        with self.lock:
            t, hb = self.beats.get(service, (0.0, None))
        return hb if t > after else None

    def newest(self, service: str) -> Heartbeat:
        """The newest heartbeat of ``service``; SystemExit if none came yet."""
        hb = self.beat(service)
        if hb is None:
            raise SystemExit(f"no heartbeat from the {service} yet")
        return hb

    def wait(self, pred, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return time.monotonic()
            time.sleep(0.02)
        return None

    def driving(self, after: float = 0.0) -> bool:
        ctl, rob = self.beat("controller", after), self.beat("robot", after)
        return (
            ctl is not None
            and ctl.state == "active"
            and rob is not None
            and rob.info.get("command_source") == "controller"
            and not rob.info.get("damping")
            and not rob.info.get("standby")
        )

    def z_between(self, t0: float, t1: float) -> np.ndarray:
        with self.lock:
            return np.array([z for t, z in self.z if t0 <= t <= t1])


def cli(action: str, endpoint: str) -> str:
    out = safety_cli(action, endpoint, "/nonexistent", 5.0, "--reason", "estop_multihost")
    if out.returncode != 0:
        raise SystemExit(f"bifrost {action} failed: {out.stdout}{out.stderr}")
    return out.stdout.strip()


def client(endpoint: str, controller_pid: int, n_estops: int) -> dict:
    c = Client(endpoint)
    try:
        if c.wait(c.driving, 120) is None:
            raise SystemExit("the controller never drove the robot")
        time.sleep(2.0)
        os.kill(controller_pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        standby = c.wait(
            lambda: (b := c.beat("robot", t_stop)) is not None and bool(b.info.get("standby")), 3
        )
        latencies = []
        for i in range(n_estops):
            before = c.newest("robot").info.get("estops", 0)
            t0 = time.monotonic()
            c.safety.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason=f"series {i}"))
            if (
                c.wait(
                    lambda t0=t0, before=before: (
                        (b := c.beat("robot", t0)) is not None and b.info.get("estops", 0) > before
                    ),
                    5,
                )
                is None
            ):
                raise SystemExit(f"e-stop {i} was not confirmed by the bridge")
            latencies.append(float(c.newest("robot").info["estop_latency_ms"]))
            c.safety.put(SafetyCommand(stamp_ns=now_ns(), action="rearm", reason=f"series {i}"))
            t1 = time.monotonic()
            c.wait(
                lambda t1=t1: (b := c.beat("robot", t1)) is not None and not b.info.get("estop"), 5
            )
        lat = np.array(latencies)
        bound_ms = 2e3 / STATE_RATE_HZ
        print(
            "e-stops with the controller SIGSTOPped (standby engaged first:"
            f" {standby is not None}): latency stamp -> damping applied p50 {np.median(lat):.2f}"
            f" ms, max {lat.max():.2f} ms, {int((lat <= bound_ms).sum())}/{lat.size} within 2 state"
            f" periods ({bound_ms:.0f} ms)",
            flush=True,
        )

        print(cli("estop", endpoint), flush=True)
        time.sleep(1.0)
        t_hang = time.monotonic()
        os.kill(controller_pid, signal.SIGCONT)
        latched = c.wait(
            lambda: (
                (b := c.beat("controller", t_hang)) is not None
                and b.state == "damping"
                and b.info.get("estop")
            ),
            10,
        )
        z_hang = c.z_between(t_hang - 1.0, t_hang)
        t_rearm = time.monotonic()
        print(cli("rearm", endpoint), flush=True)
        t_active = c.wait(lambda: c.driving(t_rearm), 30)
        time.sleep(3.0)
        with c.lock:
            modes = [m for t, m in c.modes if t >= t_rearm]
        seq = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
        z_after = c.z_between(t_active or t_rearm, time.monotonic())
        row = {
            "estops": int(lat.size),
            "estop_latency_ms_p50": float(np.median(lat)),
            "estop_latency_ms_max": float(lat.max()),
            "within_2_periods": int((lat <= bound_ms).sum()),
            "controller_latched_after_sigcont": latched is not None,
            "rearm_modes": seq,
            "rearm_to_active_s": None if t_active is None else round(t_active - t_rearm, 2),
            "pelvis_hanging_m": float(z_hang.mean()) if z_hang.size else None,
            "pelvis_after_rearm_m_min": float(z_after.min()) if z_after.size else None,
            "pelvis_after_rearm_m_last": float(z_after[-1]) if z_after.size else None,
        }
        print(
            "controller after SIGCONT latched in damping:"
            f" {row['controller_latched_after_sigcont']}; after `bifrost rearm`:"
            f" {' -> '.join(seq)}, active after {row['rearm_to_active_s']} s; pelvis hanging"
            f" {row['pelvis_hanging_m']:.3f} m, after the ramp"
            f" {row['pelvis_after_rearm_m_last']:.3f} m",
            flush=True,
        )
        return row
    finally:
        try:
            os.kill(controller_pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        c.bus.close()


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    p.add_argument("--estops", type=int, default=10, help="e-stops in the series")
    p.add_argument(
        "--client", default="", help=argparse.SUPPRESS
    )  # endpoint: run as the GPU host's client
    p.add_argument("--controller-pid", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.client:
        print(json.dumps(client(a.client, a.controller_pid, a.estops)))
        return
    reason = _netns_reason()
    if reason:
        raise SystemExit(f"estop_multihost: {reason}")
    endpoint = f"tcp/{ROBOT_IP}:{PORT}"
    with two_hosts() as hosts:
        bus = ("--bus.connect", endpoint, "--bus.config-file", CLIENT_CONFIG)
        log_path = Path(tempfile.mkdtemp(prefix="estop_multihost_")) / "robot_host.log"
        log_path.touch()  # one log, every robot-host process appending to it

        def robot_host(module: str, *args: str) -> subprocess.Popen:
            return spawn(module, *args, log=log_path, append=True, netns=hosts["robot"])

        procs = [robot_host("common.router", "--listen", endpoint)]
        try:
            time.sleep(1.0)
            procs.append(
                robot_host(
                    "services.robot", *bus, "robot:mujoco", "--robot.no-table", "--robot.gantry"
                )
            )
            procs.append(robot_host("services.controller", *bus))
            procs.append(
                robot_host(
                    "services.capture.synthetic",
                    "--motion",
                    "stand",
                    "--loop",
                    "--duration-s",
                    "3600",
                    "--connect",
                    endpoint,
                )
            )
            res = run_module(
                "benchmarks.estop_multihost",
                "--client",
                endpoint,
                "--controller-pid",
                str(procs[2].pid),
                "--estops",
                str(a.estops),
                netns=hosts["gpu"],
                timeout_s=400,
            )
            sys.stdout.write(res.stdout)
            if res.returncode != 0:
                raise SystemExit(
                    f"the client failed:\n{res.stderr[-3000:]}\nrobot host log: {log_path}"
                )
        finally:
            stop_processes(reversed(procs))


if __name__ == "__main__":
    main()
