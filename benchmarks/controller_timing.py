"""Controller tick timing at 50 Hz with the sim and the reference pipeline beside it.

Router, simulated G1 (realtime, its own process), TWIST2 controller, and the reference
pipeline (scripted human keypoints at 90 Hz → ``python -m services.retarget`` (SKR)) run
as separate processes on loopback for ``--seconds``, once with real-time priorities
(controller SCHED_FIFO 50, robot 45, router 40, capture/retarget 30) and once with every
process at normal priority. Reports the tick period jitter p99 |period − 20 ms| (budget
≤ 2 ms, ARCHITECTURE.md), policy inference time, the controller's compute per tick, the
sim's real-time factor and the load average; plus, as the peer figure from the same
machine, the lockstep (no bus) tick cost.

Last line: JSON with ``jitter_p99_ms``, ``policy_ms``, ``sim_rtf`` (of the RT run, the
default deployment) and the same figures per run under ``runs``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.controller_tracking import Stack


def steal_s() -> float:
    """CPU time the hypervisor took from this VM's vCPUs since boot [s] (/proc/stat; 0 if unknown).

    No scheduling priority inside the VM helps against it: a stall that hits every
    process at once, whatever its priority, with steal time rising, is the host's.
    """
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def bus_run(seconds: float, rt: bool) -> dict:
    load0 = [round(x, 2) for x in os.getloadavg()]
    steal0 = steal_s()
    with tempfile.TemporaryDirectory() as tmp:
        stack = Stack(Path(tmp), rt=rt)
        try:
            stack.publish("tour")
            time.sleep(seconds)
            ticks = stack.ticks()
        finally:
            result = stack.close()
    t = np.array([x["t"] for x in ticks])
    periods = np.diff(t)[50:]  # skip start-up
    jitter = np.abs(periods - 0.02) * 1e3
    policy = np.array([x["policy_ms"] for x in ticks if x["policy_ms"] > 0])
    compute = np.array([x["compute_ms"] for x in ticks])
    return {
        "rt": rt,
        "ticks": len(ticks),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
        "jitter_max_ms": float(jitter.max()),
        "period_mean_ms": float(periods.mean() * 1e3),
        "overruns": result["controller"].get("overruns"),
        "policy_ms": float(policy.mean()) if policy.size else None,
        "policy_p99_ms": float(np.percentile(policy, 99)) if policy.size else None,
        "compute_ms_mean": float(compute.mean()),
        "compute_ms_p99": float(np.percentile(compute, 99)),
        "sim_rtf": result["robot"].get("sim_rtf"),
        "command_latency_p99_ms": result["robot"].get("command_latency_p99_ms"),
        "fell": any("fall" in x["faults"] for x in ticks),
        "modes": sorted({x["mode"] for x in ticks}),
        "late_wakeup_p99_ms": float(np.percentile([x.get("late_ms", 0.0) for x in ticks[50:]], 99)),
        "steal_s": round(steal_s() - steal0, 2),
        "load_avg_before": load0,
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }


def lockstep_peer(seconds: float = 5.0) -> dict:
    from services.capture.synthetic import motion
    from services.controller import ControllerConfig
    from services.controller.loop import run_lockstep
    from services.robot.mujoco_sim import MujocoSimRobot

    mo = motion("walk", loop=True)
    with MujocoSimRobot(table=False) as robot:
        t0 = time.perf_counter()
        r = run_lockstep(
            robot, lambda t: mo.at(t, stamp_ns=int(1e9 + t * 1e9)), seconds, ControllerConfig()
        )
        wall = time.perf_counter() - t0
    return {
        "lockstep_rtf": seconds / wall,
        "lockstep_tick_ms": wall / r.ticks * 1e3,
        "lockstep_policy_ms": float(np.mean(r.policy_s[r.policy_s > 0]) * 1e3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument(
        "--rt",
        choices=["both", "on", "off"],
        default="both",
        help="real-time priorities: run with them, without them, or both",
    )
    a = ap.parse_args()
    runs = []
    for rt in {"both": (True, False), "on": (True,), "off": (False,)}[a.rt]:
        r = bus_run(a.seconds, rt)
        print(json.dumps(r), flush=True)
        runs.append(r)
    head = runs[0]
    out = {
        k: head[k]
        for k in (
            "jitter_p99_ms",
            "jitter_max_ms",
            "policy_ms",
            "policy_p99_ms",
            "compute_ms_mean",
            "sim_rtf",
            "rt",
            "fell",
            "steal_s",
        )
    }
    out["budget_jitter_p99_ms"] = 2.0
    out["runs"] = runs
    out.update(lockstep_peer())
    out["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
