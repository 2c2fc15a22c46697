"""Controller tick timing at 50 Hz with the sim and a reference publisher beside it.

Router, simulated G1 (realtime, its own process), TWIST2 controller and a synthetic
reference publisher run as separate processes on loopback for ``--seconds``. Reports
the tick period jitter p99 |period − 20 ms| (budget ≤ 2 ms, ARCHITECTURE.md), policy
inference time, the controller's compute per tick and the sim's real-time factor;
plus, as the peer figure from the same machine, the lockstep (no bus) tick cost.

Last line: JSON with ``jitter_p99_ms``, ``policy_ms``, ``sim_rtf`` and more.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]

from controller_tracking import Stack  # noqa: E402


def lockstep_peer(seconds: float = 5.0) -> dict:
    from services.controller import ControllerConfig
    from services.controller.loop import run_lockstep
    from services.controller.synthetic import motion
    from services.robot.mujoco_sim import MujocoSimRobot

    mo = motion("walk", loop=True)
    with MujocoSimRobot(table=False) as robot:
        t0 = time.perf_counter()
        r = run_lockstep(robot, lambda t: mo.at(t, stamp_ns=int(1e9 + t * 1e9)), seconds, ControllerConfig())
        wall = time.perf_counter() - t0
    return {"lockstep_rtf": seconds / wall, "lockstep_tick_ms": wall / r.ticks * 1e3,
            "lockstep_policy_ms": float(np.mean(r.policy_s[r.policy_s > 0]) * 1e3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rt-priority", type=int, default=50, help="controller SCHED_FIFO priority (0: off)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        stack = Stack(Path(tmp), ["--rt-priority", str(a.rt_priority)])
        try:
            stack.publish("walk", "--loop", "--duration-s", str(a.seconds + 5))
            time.sleep(a.seconds)
            ticks = stack.ticks()
        finally:
            result = stack.close()
    t = np.array([x["t"] for x in ticks])
    periods = np.diff(t)[50:]  # skip start-up
    jitter = np.abs(periods - 0.02) * 1e3
    policy = np.array([x["policy_ms"] for x in ticks if x["policy_ms"] > 0])
    compute = np.array([x["compute_ms"] for x in ticks])
    out = {
        "ticks": len(ticks),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
        "jitter_max_ms": float(jitter.max()),
        "period_mean_ms": float(periods.mean() * 1e3),
        "policy_ms": float(policy.mean()) if policy.size else None,
        "policy_p99_ms": float(np.percentile(policy, 99)) if policy.size else None,
        "compute_ms_mean": float(compute.mean()),
        "compute_ms_p99": float(np.percentile(compute, 99)),
        "sim_rtf": result["robot"].get("sim_rtf"),
        "fell": any("fall" in x["faults"] for x in ticks),
        "budget_jitter_p99_ms": 2.0,
    }
    out.update(lockstep_peer())
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
