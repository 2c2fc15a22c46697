"""Acceptance runs of the controller with the bus in the loop (issue #3, items 1 and 3).

Router, simulated G1 (realtime), TWIST2 controller and a reference publisher run as
separate processes on loopback. For each motion the script reports whether the robot
fell, the mean joint tracking error while active and the root drift, with and without
the root-drift correction; then the fault runs (reference stops, publisher SIGSTOPped).

    .venv/bin/python benchmarks/controller_tracking.py [--quick]

Last line: one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(args: list[str], log: Path, rt_priority: int = 0) -> subprocess.Popen:
    """A Python subprocess; ``rt_priority`` > 0 starts it under ``chrt -f`` (all its threads FIFO)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    prefix = ["chrt", "-f", str(rt_priority)] if rt_priority > 0 else []
    return subprocess.Popen([*prefix, PY, *args], cwd=ROOT, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def _stop(p: subprocess.Popen, timeout: float = 10.0) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGCONT)
        p.terminate()
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class Stack:
    """Router + robot + controller as subprocesses; the reference publisher is started by the caller."""

    def __init__(self, workdir: Path, controller_args: list[str] = (), robot_args: list[str] = (),
                 robot_id: str = "acc", router_rt_priority: int = 0):
        self.dir = workdir
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.robot_id = robot_id
        self.controller_log = workdir / "controller_ticks.jsonl"
        bus = ["--bus.robot-id", robot_id, "--bus.connect", self.endpoint]
        self.router = _spawn(["-m", "common.router", "--listen", self.endpoint], workdir / "router.log",
                             router_rt_priority)
        time.sleep(0.8)
        self.robot = _spawn(["-m", "services.robot", *bus, *robot_args], workdir / "robot.log")
        self.controller = _spawn(["-m", "services.controller", *bus, "--log-path", str(self.controller_log),
                                  *controller_args], workdir / "controller.log")
        self.publisher: subprocess.Popen | None = None
        self._wait_ready()

    def _wait_ready(self, timeout: float = 60.0) -> None:
        # The controller writes its tick log from the first tick on; the robot publishes once connected.
        t_end = time.time() + timeout
        while time.time() < t_end:
            for p, name in ((self.robot, "robot"), (self.controller, "controller")):
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited early:\n{(self.dir / f'{name}.log').read_text()[-3000:]}")
            if self.controller_log.exists() and self.controller_log.stat().st_size > 0:
                time.sleep(0.5)
                return
            time.sleep(0.2)
        raise RuntimeError("controller did not start ticking")

    def publish(self, motion: str, *extra: str) -> subprocess.Popen:
        self.publisher = _spawn(["-m", "services.controller.synthetic", "--motion", motion, "--connect",
                                 self.endpoint, "--robot-id", self.robot_id, *extra], self.dir / "publisher.log")
        return self.publisher

    def close(self) -> dict:
        for p in (self.publisher, self.controller, self.robot):
            if p is not None:
                _stop(p)
        _stop(self.router)
        out = {}
        for name in ("controller", "robot"):
            lines = (self.dir / f"{name}.log").read_text().strip().splitlines()
            try:
                out[name] = json.loads(lines[-1])
            except (IndexError, json.JSONDecodeError):
                out[name] = {"log_tail": "\n".join(lines[-20:])}
        return out

    def ticks(self) -> list[dict]:
        return [json.loads(line) for line in self.controller_log.read_text().splitlines() if line.strip()]


RT_PRIORITY = ["--rt-priority", "50"]  # SCHED_FIFO for the controller; on 2 shared cores it matters


def tracking_run(motion: str, drift: bool, workdir: Path, tail_s: float = 2.0) -> dict:
    """One motion on the bus; figures over the ticks while active."""
    args = ["--drift.enabled" if drift else "--drift.no-enabled", *RT_PRIORITY]
    stack = Stack(workdir, args)
    try:
        pub = stack.publish(motion)
        pub.wait(timeout=200)
        time.sleep(tail_s)
        ticks = stack.ticks()
    finally:
        result = stack.close()
    active = [t for t in ticks if t["mode"] == "active"]
    je = np.array([t["joint_err"] for t in active if t["joint_err"] is not None], float)
    re = np.array([t["root_err"] for t in active if t["root_err"] is not None], float)
    ye = np.array([t["yaw_err"] for t in active if t["yaw_err"] is not None], float)
    z = np.array([t["base_z"] for t in ticks if t["base_z"] is not None], float)
    fell = any("fall" in t["faults"] for t in ticks)
    return {
        "motion": motion, "drift_correction": drift, "fell": fell, "active_ticks": len(active),
        "active_s": len(active) * 0.02,
        "mean_joint_error_rad": float(je[np.isfinite(je)].mean()) if je.size else None,
        "mean_root_drift_m": float(re[np.isfinite(re)].mean()) if re.size else None,
        "final_root_drift_m": float(re[np.isfinite(re)][-1]) if re.size else None,
        "final_yaw_error_rad": float(ye[np.isfinite(ye)][-1]) if ye.size else None,
        "min_pelvis_height_m": float(z.min()) if z.size else None,
        "jitter_p99_ms": result["controller"].get("jitter_p99_ms"),
        "sim_rtf": result["robot"].get("sim_rtf"),
    }


def fault_run(kind: str, workdir: Path, hold_timeout_s: float = 1.0) -> dict:
    """Reference stops (``stop``) or its publisher is SIGSTOPped (``sigstop``)."""
    stack = Stack(workdir, ["--safety.hold-timeout-s", str(hold_timeout_s), *RT_PRIORITY])
    try:
        if kind == "stop":
            pub = stack.publish("stand", "--duration-s", "8", "--stop-after-s", "4")
        else:
            pub = stack.publish("stand", "--duration-s", "30")
        time.sleep(4.0 + 2.5)  # ~2.5 s to start the publisher process, then 4 s of reference
        if kind == "sigstop":
            pub.send_signal(signal.SIGSTOP)
        time.sleep(hold_timeout_s + 1.5)
        ticks = stack.ticks()
    finally:
        result = stack.close()
    last_ref = max((i for i, t in enumerate(ticks) if t["ref_age_ticks"] == 0), default=None)
    first_hold = next((i for i, t in enumerate(ticks) if last_ref is not None and i > last_ref
                       and t["mode"] == "hold"), None)
    first_damp = next((i for i, t in enumerate(ticks) if first_hold is not None and i > first_hold
                       and t["mode"] == "damping"), None)
    return {
        "fault": kind, "was_active": any(t["mode"] == "active" for t in ticks),
        "ticks_to_hold": None if first_hold is None else first_hold - last_ref,
        "s_hold_to_damping": None if first_damp is None else (first_damp - first_hold) * 0.02,
        "final_mode": ticks[-1]["mode"] if ticks else None,
        "transitions": result["controller"].get("transitions"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="walk only, no 60 s stand")
    ap.add_argument("--motions", nargs="*", default=None)
    ap.add_argument("--drift", choices=["both", "on", "off"], default="both")
    ap.add_argument("--no-faults", action="store_true")
    a = ap.parse_args()
    drifts = {"both": (False, True), "on": (True,), "off": (False,)}[a.drift]
    motions = a.motions or (["walk"] if a.quick else ["stand", "walk", "turn", "crouch", "reach"])
    out: dict = {"runs": [], "faults": []}
    with tempfile.TemporaryDirectory() as tmp:
        for m in motions:
            for drift in ((False,) if m == "stand" else drifts):
                d = Path(tmp) / f"{m}_{int(drift)}"
                d.mkdir()
                r = tracking_run(m, drift, d)
                print(json.dumps(r), flush=True)
                out["runs"].append(r)
        if not a.quick and not a.no_faults:
            for kind in ("stop", "sigstop"):
                d = Path(tmp) / f"fault_{kind}"
                d.mkdir()
                r = fault_run(kind, d)
                print(json.dumps(r), flush=True)
                out["faults"].append(r)
    out["falls"] = sum(r["fell"] for r in out["runs"])
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
