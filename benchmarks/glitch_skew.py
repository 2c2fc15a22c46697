"""Keypoint glitches and clock skew on the live bus stack.

Router, simulated G1 (realtime), TWIST2 controller and the retarget service (SKR,
collection mode) run as processes on loopback (``benchmarks/controller_tracking.Stack``),
fed by the scripted standing human at 90 Hz (``services.capture.human_motions --motion
stand``). Once the controller is active, a *second publisher* on the keypoint key (a
thread of this script, its own Zenoh session) adds bad frames for ``--bad-s`` seconds:

- case ``glitch``: 10 frames/s of the standing pose with the whole body 5 m away (x + 5 m);
- case ``skew``: 1 frame/s of the standing pose stamped an hour ahead.

Per case: whether the G1 stayed up (lowest pelvis height while the bad frames flowed),
the controller's active share over that window and its holds, bad frames sent vs
counted by the retarget service under their error class, what reached the controller
(its rejected references by class), the controller's tick lateness and overruns (to
tell CPU starvation from logic), and the load average.

    .venv/bin/python -m benchmarks.glitch_skew [--cases glitch skew] [--bad-s 30] [--no-rt]

Last line: one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.controller_tracking import Stack
from common.bus import Bus, BusConfig
from common.messages import KeypointFrame, now_ns
from common.realtime import Ticker
from common.topics import HEARTBEAT, KEYPOINTS
from services.capture.human_motions import HumanMotion

HOUR_NS = 3600 * 10**9
CASES = {  # name: (rate of bad frames [Hz], the error class that must count them)
    "glitch": (10.0, "KeypointJumpError"),
    "skew": (1.0, "FutureStampError"),
}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def bad_frame(case: str, pose) -> KeypointFrame:
    valid = np.ones(len(pose.pos_m), bool)
    if case == "glitch":
        return KeypointFrame(
            stamp_ns=now_ns(), pos_m=pose.pos_m + [5.0, 0.0, 0.0], quat=pose.quat, valid=valid
        )
    return KeypointFrame(stamp_ns=now_ns() + HOUR_NS, pos_m=pose.pos_m, quat=pose.quat, valid=valid)


def publish_bad(case: str, bus_cfg: BusConfig, duration_s: float) -> int:
    """Publish the case's bad frames at its rate for ``duration_s`` [s]; returns the count sent."""
    rate_hz, _ = CASES[case]
    pose = HumanMotion("stand").pose_at(0.0)  # the stand holds one pose: the good stream's
    sent = 0
    with Bus(bus_cfg, "glitcher") as bus:
        pub = bus.publisher(KEYPOINTS)
        time.sleep(0.3)  # the session joins the router
        ticker = Ticker(1.0 / rate_hz)
        t_end = time.perf_counter() + duration_s
        while time.perf_counter() < t_end:
            pub.put(bad_frame(case, pose))
            sent += 1
            ticker.wait()
    return sent


def run_case(case: str, workdir: Path, bad_s: float, rt: bool) -> dict:
    load0 = _load()
    stack = Stack(workdir, rt=rt)
    bus_cfg = BusConfig(robot_id=stack.robot_id, connect=(stack.endpoint,))
    beats: dict[str, object] = {}
    try:
        with Bus(bus_cfg, "bench") as bus:
            for name in ("retarget", "controller"):
                bus.subscriber(
                    HEARTBEAT, callback=lambda b, n=name: beats.__setitem__(n, b), service=name
                )
            stack.publish("stand")
            t_end = time.time() + 40
            while time.time() < t_end and sum(t["mode"] == "active" for t in stack.ticks()) < 100:
                time.sleep(0.2)
            errors0 = dict(getattr(beats.get("retarget"), "errors", {}))
            t0 = time.perf_counter()
            sent = publish_bad(case, bus_cfg, bad_s)
            t1 = time.perf_counter()
            time.sleep(1.5)  # two heartbeats after the last bad frame
            retarget, controller = beats.get("retarget"), beats.get("controller")
            ticks = stack.ticks()
    finally:
        result = stack.close()
    _, error_class = CASES[case]
    window = [t for t in ticks if t0 <= t["t"] <= t1]
    z = np.array([t["base_z"] for t in window if t.get("base_z") is not None], float)
    late = np.array([t["late_ms"] for t in window], float)
    r_errors = dict(getattr(retarget, "errors", {}))
    counted = r_errors.get(error_class, 0) - errors0.get(error_class, 0)
    summary = result["controller"]
    return {
        "case": case,
        "bad_rate_hz": CASES[case][0],
        "bad_s": round(t1 - t0, 1),
        "was_active_before": bool(ticks)
        and any(t["mode"] == "active" for t in ticks if t["t"] < t0),
        "fell": any("fall" in t["faults"] for t in window),
        "min_pelvis_height_m": round(float(z.min()), 3) if z.size else None,
        "active_share": round(sum(t["mode"] == "active" for t in window) / max(len(window), 1), 3),
        "holds": sum(
            1 for a, b in itertools.pairwise(window) if a["mode"] != "hold" and b["mode"] == "hold"
        ),
        "reference_stale_ticks": sum("reference_stale" in t["faults"] for t in window),
        "bad_sent": sent,
        "error_class": error_class,
        "bad_counted": counted,
        "retarget_errors": r_errors,
        "retarget_last_error": getattr(retarget, "last_error", ""),
        "retarget_segments": getattr(retarget, "info", {}).get("segments"),
        "controller_rejected": summary.get("rejected_references"),
        "controller_late_ms_p99": round(float(np.percentile(late, 99)), 2) if late.size else None,
        "controller_late_ms_max": round(float(late.max()), 2) if late.size else None,
        "controller_overruns": summary.get("overruns"),
        "controller_heartbeat_errors": dict(getattr(controller, "errors", {})),
        "transitions": summary.get("transitions"),
        "load_avg_before": load0,
        "load_avg_after": _load(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--bad-s", type=float, default=30.0, help="how long the bad frames flow [s]")
    ap.add_argument("--no-rt", action="store_true", help="every process at normal priority")
    a = ap.parse_args()
    out: dict = {"cases": [], "rt": not a.no_rt, "load_avg_start": _load()}
    with tempfile.TemporaryDirectory() as tmp:
        for case in a.cases:
            d = Path(tmp) / case
            d.mkdir()
            r = run_case(case, d, a.bad_s, not a.no_rt)
            print(json.dumps(r), flush=True)
            out["cases"].append(r)
    out["stayed_up"] = all(not r["fell"] for r in out["cases"])
    out["all_counted"] = all(r["bad_counted"] == r["bad_sent"] for r in out["cases"])
    out["load_avg_end"] = _load()
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
