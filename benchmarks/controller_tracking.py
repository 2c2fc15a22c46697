"""Acceptance runs of the controller with the bus in the loop: tracking, root drift, faults.

Router, simulated G1 (realtime), TWIST2 controller and the reference pipeline run as
separate processes on loopback. The reference pipeline (``--source skr``, the default)
is the real one: a scripted human (``services.capture.human_motions``, K5 keypoints
at 90 Hz) → ``python -m services.retarget`` (SKR) → references; ``--source synthetic``
publishes the older joint-space motions instead. For each motion the script reports
whether the robot fell, the mean joint tracking error while active, the root drift with
and without the root-drift correction and the load average; the same SKR references run
in lockstep (no bus) as the peer figure; then the fault runs (keypoints stop, the
retarget process SIGSTOPped).

Priorities (``--rt``, default on): controller SCHED_FIFO 50, robot bridge 45, router
40, capture and retarget 30 — on a few cores shared with other work, a process at normal
priority can be starved long enough for its reference gap to be a hold (in which the
tracker balances the G1 on the held reference).

    .venv/bin/python -m benchmarks.controller_tracking [--quick] [--no-rt] [--motions walk turn]

Last line: one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.harness import loopback_endpoint, spawn, start_router, stop_processes

PRIO = {"controller": 50, "robot": 45, "router": 40, "pipeline": 30}


class Stack:
    """Router + robot + controller (+ retarget for SKR) as subprocesses; the caller starts the
    source."""

    def __init__(
        self,
        workdir: Path,
        controller_args: Sequence[str] = (),
        robot_args: Sequence[str] = (),
        retarget_args: Sequence[str] = (),
        robot_id: str = "acc",
        rt: bool = True,
        source: str = "skr",
    ):
        self.dir = workdir
        self.endpoint = loopback_endpoint()
        self.robot_id = robot_id
        self.rt = rt
        self.source = source
        self.controller_log = workdir / "controller_ticks.jsonl"
        bus = ["--bus.robot-id", robot_id, "--bus.connect", self.endpoint]
        prio = PRIO if rt else dict.fromkeys(PRIO, 0)
        self.router = start_router(self.endpoint, workdir / "router.log", prio["router"])
        self.robot = spawn(
            "services.robot",
            *bus,
            "--rt-priority",
            str(prio["robot"]),
            *robot_args,
            log=workdir / "robot.log",
        )
        self.controller = spawn(
            "services.controller",
            *bus,
            "--log-path",
            str(self.controller_log),
            "--rt-priority",
            str(prio["controller"]),
            *controller_args,
            log=workdir / "controller.log",
        )
        self.retarget = (
            spawn(
                "services.retarget",
                *bus,
                *retarget_args,
                log=workdir / "retarget.log",
                rt_priority=prio["pipeline"],
            )
            if source == "skr"
            else None
        )
        self.publisher: subprocess.Popen | None = None
        self._wait_ready()

    def _procs(self):
        yield self.robot, "robot"
        yield self.controller, "controller"
        if self.retarget is not None:
            yield self.retarget, "retarget"

    def _wait_ready(self, timeout: float = 60.0) -> None:
        # The controller writes its tick log from the first tick on; the retarget logs "up".
        t_end = time.time() + timeout
        while time.time() < t_end:
            for p, name in self._procs():
                if p.poll() is not None:
                    raise RuntimeError(
                        f"{name} exited early:\n{(self.dir / f'{name}.log').read_text()[-3000:]}"
                    )
            ticking = self.controller_log.exists() and self.controller_log.stat().st_size > 0
            up = self.retarget is None or " up" in (self.dir / "retarget.log").read_text()
            if ticking and up:
                time.sleep(0.5)
                return
            time.sleep(0.2)
        raise RuntimeError("controller or retarget did not start")

    def publish(self, motion: str, *extra: str) -> subprocess.Popen:
        """Start the reference source: human keypoints (SKR) or synthetic joint-space references."""
        module = (
            "services.capture.human_motions"
            if self.source == "skr"
            else "services.capture.synthetic"
        )
        self.publisher = spawn(
            module,
            "--motion",
            motion,
            "--connect",
            self.endpoint,
            "--robot-id",
            self.robot_id,
            *extra,
            log=self.dir / "publisher.log",
            rt_priority=PRIO["pipeline"] if self.rt else 0,
        )
        return self.publisher

    def close(self) -> dict:
        for p in (self.publisher, self.retarget, self.controller, self.robot, self.router):
            stop_processes([p])
        out = {}
        for name in ("controller", "robot"):
            lines = (self.dir / f"{name}.log").read_text().strip().splitlines()
            try:
                out[name] = json.loads(lines[-1])
            except (IndexError, json.JSONDecodeError):
                out[name] = {"log_tail": "\n".join(lines[-20:])}
        return out

    def ticks(self) -> list[dict]:
        return [
            json.loads(line)
            for line in self.controller_log.read_text().splitlines()
            if line.strip()
        ]


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _figures(ticks: list[dict]) -> dict:
    active = [t for t in ticks if t["mode"] == "active"]

    def arr(key: str, rows: list[dict]) -> np.ndarray:
        a = np.array([t[key] for t in rows if t.get(key) is not None], float)
        return a[np.isfinite(a)]

    je, re, ye = arr("joint_err", active), arr("root_err", active), arr("yaw_err", active)
    z = arr("base_z", ticks)
    return {
        "fell": any("fall" in t["faults"] for t in ticks),
        "active_s": round(len(active) * 0.02, 2),
        "final_mode": ticks[-1]["mode"] if ticks else None,
        "holds": sum(
            1 for a, b in itertools.pairwise(ticks) if a["mode"] != "hold" and b["mode"] == "hold"
        ),
        "mean_joint_error_rad": float(je.mean()) if je.size else None,
        "mean_root_drift_m": float(re.mean()) if re.size else None,
        "final_root_drift_m": float(re[-1]) if re.size else None,
        "max_root_drift_m": float(re.max()) if re.size else None,
        "final_yaw_error_rad": float(ye[-1]) if ye.size else None,
        "min_pelvis_height_m": float(z.min()) if z.size else None,
        "state_age_p99_ms": float(np.percentile(arr("state_age_ms", active), 99))
        if active
        else None,
    }


def tracking_run(
    motion: str,
    drift: bool,
    workdir: Path,
    tail_s: float = 1.0,
    rt: bool = True,
    source: str = "skr",
    controller_args: Sequence[str] = (),
) -> dict:
    """One motion on the bus; figures over the ticks while active. ``controller_args``
    follow the drift flag (the later of two settings wins)."""
    args = ["--drift.enabled" if drift else "--drift.no-enabled", *controller_args]
    load0 = _load()
    stack = Stack(workdir, args, rt=rt, source=source)
    try:
        pub = stack.publish(motion)
        pub.wait(timeout=200)
        time.sleep(tail_s)
        ticks = stack.ticks()
    finally:
        result = stack.close()
    return {
        "motion": motion,
        "source": source,
        "drift_correction": drift,
        "rt": rt,
        **_figures(ticks),
        "jitter_p99_ms": result["controller"].get("jitter_p99_ms"),
        "transitions": result["controller"].get("transitions"),
        "sim_rtf": result["robot"].get("sim_rtf"),
        "command_latency_p99_ms": result["robot"].get("command_latency_p99_ms"),
        "load_avg_before": load0,
        "load_avg_after": _load(),
    }


def lockstep_run(motion: str, drift: bool, tail_s: float = 2.0) -> dict:
    """The same SKR references without the bus (the controller and the sim in lockstep): the peer
    figure."""
    from services.capture.human_motions import HumanMotion
    from services.controller import ControllerConfig, DriftConfig
    from services.controller.loop import run_lockstep
    from services.retarget.offline import SkrTrack
    from services.robot.mujoco_sim import MujocoSimRobot

    track = SkrTrack(HumanMotion(motion).frames())
    with MujocoSimRobot(table=False) as robot:
        r = run_lockstep(
            robot,
            lambda t: track.reference_at(t, stamp_ns=int(1e9 + t * 1e9), seq=int(round(t * 50))),
            track.duration_s + tail_s,
            ControllerConfig(drift=DriftConfig(enabled=drift)),
        )
    s = r.summary()
    return {
        "motion": motion,
        "source": "skr",
        "drift_correction": drift,
        "lockstep": True,
        "fell": s["fell"],
        "mean_joint_error_rad": s["mean_joint_error_rad"],
        "mean_root_drift_m": s["mean_root_error_m"],
        "final_root_drift_m": s["final_root_error_m"],
        "max_root_drift_m": s["max_root_error_m"],
        "final_yaw_error_rad": s["final_yaw_error_rad"],
        "min_pelvis_height_m": s["min_base_height_m"],
    }


def fault_run(kind: str, workdir: Path, hold_timeout_s: float = 1.0, rt: bool = True) -> dict:
    """The keypoint stream stops (``stop``) or the retarget process is SIGSTOPped (``sigstop``)."""
    stack = Stack(workdir, ["--safety.hold-timeout-s", str(hold_timeout_s)], rt=rt)
    try:
        pub = stack.publish("stand")  # 60 s of standing keypoints
        t_end = time.time() + 30
        while time.time() < t_end:  # active for 3 s
            ticks = stack.ticks()
            if sum(t["mode"] == "active" for t in ticks) > 150:
                break
            time.sleep(0.2)
        if kind == "stop":
            pub.terminate()  # the keypoint stream ends; the retarget process stays up, silent
        else:
            assert stack.retarget is not None  # the stack's source is SKR (the default)
            stack.retarget.send_signal(signal.SIGSTOP)
        time.sleep(hold_timeout_s + 1.5)
        ticks = stack.ticks()
    finally:
        result = stack.close()
    last_ref = max((i for i, t in enumerate(ticks) if t["ref_age_ticks"] == 0), default=None)
    first_hold = next(
        (
            i
            for i, t in enumerate(ticks)
            if last_ref is not None and i > last_ref and t["mode"] == "hold"
        ),
        None,
    )
    after = ticks[first_hold:] if first_hold is not None else []
    heights = [t["base_z"] for t in after if t["base_z"] is not None]
    return {
        "fault": kind,
        "was_active": any(t["mode"] == "active" for t in ticks),
        "ticks_to_hold": None if first_hold is None or last_ref is None else first_hold - last_ref,
        "s_in_hold": sum(t["mode"] == "hold" for t in after) * 0.02,
        "damped": any(t["mode"] == "damping" for t in after),
        "min_pelvis_in_fault_m": min(heights) if heights else None,
        "final_mode": ticks[-1]["mode"] if ticks else None,
        "transitions": result["controller"].get("transitions"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--quick", action="store_true", help="walk only, no 60 s stand, no faults")
    ap.add_argument("--motions", nargs="*", default=None)
    ap.add_argument("--drift", choices=["both", "on", "off"], default="both")
    ap.add_argument("--source", choices=["skr", "synthetic"], default="skr")
    ap.add_argument("--no-rt", action="store_true", help="every process at normal priority")
    ap.add_argument("--no-faults", action="store_true")
    ap.add_argument("--no-lockstep", action="store_true")
    a = ap.parse_args()
    rt = not a.no_rt
    drifts = {"both": (False, True), "on": (True,), "off": (False,)}[a.drift]
    motions = a.motions or (["walk"] if a.quick else ["stand", "walk", "turn", "crouch", "reach"])
    out: dict = {
        "runs": [],
        "lockstep": [],
        "faults": [],
        "load_avg_start": _load(),
        "rt": rt,
        "source": a.source,
    }
    if not a.no_lockstep and a.source == "skr":
        for m in motions:
            for drift in (False,) if m == "stand" else drifts:
                r = lockstep_run(m, drift)
                print(json.dumps(r), flush=True)
                out["lockstep"].append(r)
    with tempfile.TemporaryDirectory() as tmp:
        for m in motions:
            for drift in (False,) if m == "stand" else drifts:
                d = Path(tmp) / f"{m}_{int(drift)}"
                d.mkdir()
                r = tracking_run(m, drift, d, rt=rt, source=a.source)
                print(json.dumps(r), flush=True)
                out["runs"].append(r)
        if not a.quick and not a.no_faults and a.source == "skr":
            for kind in ("stop", "sigstop"):
                d = Path(tmp) / f"fault_{kind}"
                d.mkdir()
                r = fault_run(kind, d, rt=rt)
                print(json.dumps(r), flush=True)
                out["faults"].append(r)
    out["falls"] = sum(r["fell"] for r in out["runs"])
    out["load_avg_end"] = _load()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
