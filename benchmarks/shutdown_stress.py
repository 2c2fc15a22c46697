"""Shutdown stress: each service started N times with its inputs flowing, then SIGTERM.

Every service (router, robot bridge with the sim, controller, retarget, capture,
recorder, status, policy with a gentle random checkpoint, robot cameras) is started
``--cycles`` times as ``python -m ...`` on its own router, with the processes that feed
it running (e.g. the retarget gets 90 Hz keypoints, the controller robot states and
references, the recorder the capture's sim streams). Once the service's own heartbeat
(its pid) is on the bus it is sent SIGTERM; every other cycle it is first SIGSTOPped for
``--stop-s`` and SIGCONTed, so its input backlog arrives at once, just before the
SIGTERM. The exit time is from SIGTERM to the process's exit; the exit status must be 0,
and the recorder must leave no unfinished ``.mcap.part``.

Prints per service the exit times p50/max [s] and fails (exit status 1) if any exit took
longer than ``--budget-s`` or failed; the last line is one JSON object.

    python -m benchmarks.shutdown_stress                       # 30 cycles of each service
    python -m benchmarks.shutdown_stress --cycles 3 --services retarget,recorder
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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.harness import (
    free_port,
    listening,
    loopback_endpoint,
    spawn,
    start_router,
    stop_processes,
    wait_until,
)
from common.bus import Bus, BusConfig, open_session
from common.lifecycle import EXIT_DEADLINE_CODE, EXIT_DEADLINE_S
from common.realtime import Ticker
from common.topics import HEARTBEAT

ROBOT_ID = "stress"
SERVICES = (
    "router",
    "robot",
    "controller",
    "retarget",
    "capture",
    "recorder",
    "status",
    "policy",
    "cameras",
)


@dataclass
class Cycle:
    exit_s: float
    rc: int | None
    stopped: bool  # SIGSTOP/SIGCONT before the SIGTERM
    problem: str = ""


@dataclass
class Result:
    service: str
    cycles: list[Cycle] = field(default_factory=list)

    def summary(self, budget_s: float) -> dict:
        t = np.array([c.exit_s for c in self.cycles]) if self.cycles else np.zeros(1)
        problems = [c.problem for c in self.cycles if c.problem] + [
            f"exit took {c.exit_s:.2f} s" for c in self.cycles if c.exit_s > budget_s
        ]
        stopped = [c.exit_s for c in self.cycles if c.stopped]
        return {
            "cycles": len(self.cycles),
            "p50_s": round(float(np.median(t)), 3),
            "max_s": round(float(t.max()), 3),
            "max_after_sigstop_s": round(max(stopped), 3) if stopped else None,
            "problems": problems,
        }


class Heartbeats:
    """The newest heartbeat per (service, pid), from a bus session of the harness."""

    def __init__(self, endpoint: str):
        self.bus = Bus(BusConfig(robot_id=ROBOT_ID, connect=(endpoint,)), "shutdown_stress")
        self._lock = threading.Lock()
        self._seen: dict[tuple[str, int], str] = {}
        self.bus.subscriber(HEARTBEAT, callback=self._on_beat, service="*")

    def _on_beat(self, beat) -> None:
        with self._lock:
            self._seen[(beat.service, beat.pid)] = beat.state

    def state(self, service: str, pid: int) -> str | None:
        with self._lock:
            return self._seen.get((service, pid))

    def any_of(self, service: str) -> bool:
        with self._lock:
            return any(s == service for s, _ in self._seen)

    def close(self) -> None:
        self.bus.close()


class Stack:
    """One router and the feeders of one service under test, as subprocesses."""

    def __init__(self, workdir: Path, checkpoint: Path | None):
        self.workdir = workdir
        self.checkpoint = checkpoint
        self.endpoint = loopback_endpoint()
        self.procs: list[subprocess.Popen] = []
        self.router = start_router(self.endpoint, workdir / "router.log")
        self.procs.append(self.router)
        self.beats = Heartbeats(self.endpoint)

    @property
    def bus(self) -> list[str]:
        return ["--bus.connect", self.endpoint, "--bus.robot-id", ROBOT_ID]

    def command(self, name: str) -> list[str]:
        """``python -m`` arguments of service ``name`` on this stack's router."""
        out = self.workdir / "recordings"
        return {
            "human": [
                "services.capture.human_motions",
                "--motion",
                "stand",
                "--connect",
                self.endpoint,
                "--robot-id",
                ROBOT_ID,
            ],
            "robot": ["services.robot", *self.bus],
            "controller": ["services.controller", *self.bus],
            "retarget": ["services.retarget", *self.bus],
            "capture": ["services.capture", "source:sim", *self.bus],
            "recorder": [
                "services.recorder",
                *self.bus,
                "--out-dir",
                str(out),
                "--autostart",
                "--task",
                "stress",
            ],
            "status": [
                "services.status",
                *self.bus,
                "--host",
                "127.0.0.1",
                "--port",
                str(free_port()),
            ],
            "policy": [
                "services.policy",
                *self.bus,
                "--checkpoint",
                str(self.checkpoint),
                "--device",
                "cpu",
                "--num-threads",
                "1",
            ],
            "cameras": ["services.robot.cameras", *self.bus, "--rate-hz", "15"],
        }[name]

    def spawn(self, name: str, args: list[str] | None = None) -> subprocess.Popen:
        module, *rest = args or self.command(name)
        proc = spawn(
            module,
            *rest,
            log=self.workdir / f"{name}.log",
            append=True,
            # PYTHONFAULTHANDLER: a SIGABRT dumps every thread's stack into the log (see one_cycle).
            env={"OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"},
        )
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen) -> None:
        stop_processes([proc])

    def close(self) -> None:
        self.beats.close()
        stop_processes(reversed(self.procs))


# Processes started once per service under test, and heartbeat names to wait for.
FEEDERS: dict[str, tuple[str, ...]] = {
    "router": (),
    "robot": ("controller",),
    "controller": ("robot", "human", "retarget"),
    "retarget": ("human",),
    "capture": (),
    "recorder": ("capture",),
    "status": ("human",),
    "policy": ("robot", "cameras"),
    "cameras": ("robot",),
}
FEEDER_BEAT = {"human": "capture"}  # human_motions publishes as the capture would
FEEDER_LIFETIME_S = {
    "human": 40.0
}  # the scripted stand motion ends after about a minute: restart it before


class RouterTraffic:
    """Keypoint-sized samples at 90 Hz through a router under test, from two client sessions."""

    def __init__(self, endpoint: str):
        cfg = BusConfig(connect=(endpoint,))
        self.pub_session, self.sub_session = open_session(cfg), open_session(cfg)
        self.received = 0
        self._sub = self.sub_session.declare_subscriber("stress/traffic", self._on_sample)
        self._pub = self.pub_session.declare_publisher("stress/traffic")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    def _on_sample(self, _sample) -> None:
        self.received += 1

    def _publish(self) -> None:
        payload = bytes(600)
        ticker = Ticker(1 / 90, spin_s=0.0)
        while ticker.wait(self._stop):
            self._pub.put(payload)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for session in (self.pub_session, self.sub_session):
            session.close()


def start_and_wait(
    stack: Stack, service: str, start_timeout_s: float
) -> tuple[subprocess.Popen, RouterTraffic | None, str]:
    """Start ``service``; returns (process, router traffic or None, problem text)."""
    if service == "router":
        endpoint = loopback_endpoint()
        proc = stack.spawn("router_under_test", ["common.router", "--listen", endpoint])
        if (
            not wait_until(lambda: listening(endpoint) or proc.poll() is not None, start_timeout_s)
            or proc.poll() is not None
        ):
            return proc, None, "router did not start"
        traffic = RouterTraffic(endpoint)
        ok = wait_until(lambda: traffic.received > 20, start_timeout_s)
        return proc, traffic, "" if ok else "no traffic through the router"
    proc = stack.spawn(service)
    want_running = service in ("retarget", "controller", "robot")  # states that say its inputs flow
    ok = wait_until(
        lambda: (
            proc.poll() is not None
            or (
                (state := stack.beats.state(service, proc.pid)) is not None
                and (not want_running or state not in ("idle", "starting"))
            )
        ),
        start_timeout_s,
    )
    if proc.poll() is not None:
        return proc, None, f"exited during start-up with {proc.returncode}"
    time.sleep(0.5)  # inputs flow into the running service
    return proc, None, "" if ok else f"no heartbeat within {start_timeout_s:.0f} s"


def recording_problem(out_dir: Path) -> str:
    """Why the recorder's newest file is not a finalized recording ("" if it is)."""
    from services.recorder.reader import read_recording
    from services.recorder.recovery import find_unfinished

    if find_unfinished(out_dir):
        return "recording left unfinished (.mcap.part) on SIGTERM"
    files = sorted(out_dir.rglob("*.mcap"), key=lambda p: p.stat().st_mtime)
    if not files:
        return "no recording written"
    if not read_recording(files[-1], with_messages=False).finalized:
        return f"{files[-1].name} not finalized on SIGTERM"
    return ""


def one_cycle(
    stack: Stack,
    service: str,
    stopped: bool,
    stop_s: float,
    start_timeout_s: float,
    kill_after_s: float,
) -> Cycle:
    proc, traffic, problem = start_and_wait(stack, service, start_timeout_s)
    try:
        if proc.poll() is None and stopped:
            proc.send_signal(signal.SIGSTOP)
            time.sleep(stop_s)
            proc.send_signal(signal.SIGCONT)
        t0 = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(kill_after_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # faulthandler writes where each thread is stuck
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            rc = None
            problem = problem or f"no exit within {kill_after_s:.0f} s of SIGTERM (killed)"
        exit_s = time.monotonic() - t0
    finally:
        if traffic is not None:
            traffic.close()
    if rc == EXIT_DEADLINE_CODE and not problem:
        problem = f"still running at its {EXIT_DEADLINE_S:.1f} s exit deadline (stacks in its log)"
    elif rc not in (0, None) and not problem:
        problem = f"exit status {rc}"
    if service == "recorder" and not problem:
        problem = recording_problem(stack.workdir / "recordings")
    return Cycle(exit_s, rc, stopped, problem)


def stress(
    services: list[str],
    cycles: int,
    stop_s: float = 1.0,
    start_timeout_s: float = 90.0,
    kill_after_s: float = 10.0,
    log=print,
    workdir: Path | None = None,
) -> dict[str, Result]:
    """Run the cycles; returns each service's exit times. Cycles 0, 2, 4... are SIGSTOPped first.

    Logs (one per process name) go under ``workdir``, a temporary directory if None.
    """
    results: dict[str, Result] = {}
    with tempfile.TemporaryDirectory(prefix="shutdown_stress_") as tmp:
        workdir = Path(workdir or tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        checkpoint = None
        if "policy" in services:
            from tests.test_policy_e2e import write_gentle_checkpoint

            checkpoint = write_gentle_checkpoint(workdir / "gentle.pt")
        for service in services:
            (workdir / service).mkdir(parents=True)
            stack = Stack(workdir / service, checkpoint)
            result = results[service] = Result(service)
            feeders: dict[str, subprocess.Popen] = {}
            started: dict[str, float] = {}  # monotonic [s]
            try:
                for i in range(cycles):
                    for feeder in FEEDERS[service]:
                        old = feeders.get(feeder)
                        if (
                            old is None
                            or old.poll() is not None
                            or time.monotonic() - started[feeder]
                            > FEEDER_LIFETIME_S.get(feeder, float("inf"))
                        ):
                            if old is not None:
                                stack.stop(old)
                            feeders[feeder], started[feeder] = stack.spawn(feeder), time.monotonic()
                            if not wait_until(
                                lambda f=feeder, s=stack, procs=feeders: s.beats.state(
                                    FEEDER_BEAT.get(f, f), procs[f].pid
                                ),
                                start_timeout_s,
                            ):
                                log(
                                    f"{service}: feeder {feeder} sent no heartbeat within"
                                    f" {start_timeout_s:.0f} s"
                                )
                    cycle = one_cycle(
                        stack, service, i % 2 == 0, stop_s, start_timeout_s, kill_after_s
                    )
                    result.cycles.append(cycle)
                    log(
                        f"{service} {i + 1}/{cycles}{' after SIGSTOP' if cycle.stopped else ''}:"
                        f" exit {cycle.exit_s:.3f} s, status"
                        f" {cycle.rc}{'; ' + cycle.problem if cycle.problem else ''}"
                    )
            finally:
                stack.close()
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=30)
    parser.add_argument(
        "--services", default=",".join(SERVICES), help=f"comma-separated, of {', '.join(SERVICES)}"
    )
    parser.add_argument(
        "--budget-s", type=float, default=2.0, help="the longest acceptable exit [s]"
    )
    parser.add_argument("--stop-s", type=float, default=1.0, help="how long a SIGSTOP lasts [s]")
    parser.add_argument(
        "--logs", type=Path, help="keep the processes' logs in this (new) directory"
    )
    args = parser.parse_args()
    services = [s for s in args.services.split(",") if s]
    unknown = sorted(set(services) - set(SERVICES))
    if unknown:
        parser.error(f"unknown services {unknown}; available: {', '.join(SERVICES)}")
    signal.signal(
        signal.SIGTERM, lambda *_: sys.exit(1)
    )  # unwind: the finally blocks stop every child
    load_start = os.getloadavg()
    t0 = time.monotonic()
    results = stress(services, args.cycles, args.stop_s, workdir=args.logs)
    summary = {name: r.summary(args.budget_s) for name, r in results.items()}
    print(
        f"\n{'service':<12}{'cycles':>7}{'p50 [s]':>9}{'max [s]':>9}{'max after SIGSTOP [s]':>23}"
    )
    for name, s in summary.items():
        print(
            f"{name:<12}{s['cycles']:>7}{s['p50_s']:>9.3f}{s['max_s']:>9.3f}"
            f"{s['max_after_sigstop_s'] or 0:>23.3f}"
        )
    failed = {name: s["problems"] for name, s in summary.items() if s["problems"]}
    for name, problems in failed.items():
        print(f"FAIL {name}: {'; '.join(problems)}", file=sys.stderr)
    print(
        json.dumps(
            {
                "budget_s": args.budget_s,
                "cycles": args.cycles,
                "ok": not failed,
                "loadavg_start": load_start,
                "loadavg_end": os.getloadavg(),
                "wall_s": round(time.monotonic() - t0, 1),
                "services": summary,
            }
        )
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
