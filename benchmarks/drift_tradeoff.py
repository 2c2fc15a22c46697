"""What the drift correction costs in joint and hand tracking, and what it buys at the end.

TWIST2 takes a root velocity and yaw rate, not a position, so the controller's drift
correction (:class:`~services.controller.config.DriftConfig`) can only move the robot onto
the reference's path by commanding velocities that the reference's legs do not show. This
runs the five real walks of :mod:`benchmarks.real_walks` in lockstep (its
``lockstep_walk``: SKR K7, controller core and sim, no bus) once per setting of
controller flags, and prints per setting the worst walk's joint tracking error, each
walk's TCP error, the end error (median, max) and the heading error at the end, and
whether #11's targets hold (joint ≤ 0.08 rad and TCP ≤ 30 mm on every walk; end within
0.3 m median and 0.6 m at worst; heading within 10°).

    .venv/bin/python -m benchmarks.drift_tradeoff [--settings "" "--drift.no-enabled" ...]

Last line: one JSON object, ``settings``: one entry per setting with those figures.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time

import numpy as np
import tyro

from benchmarks.real_walks import lockstep_walk
from common.kinematics import G1Kinematics
from common.walks import WALK_NAMES
from services.controller.config import ControllerConfig
from services.retarget import SkrConfig

DEFAULT_SETTINGS = (
    "",  # the defaults
    "--drift.no-enabled",
    "--drift.kp-pos 1",
    "--drift.kp-pos 0.5",
    "--drift.kp-pos 1 --drift.gate-floor 0",
    "--drift.kp-yaw 2",
    "--drift.max-correction-m-s 0.3",
    "--drift.max-correction-m-s 0.3 --drift.kp-yaw 2",
)


def run_setting(args: str, kin: G1Kinematics, lead_s: float, tail_s: float) -> dict:
    """The five walks under the controller flags ``args``; their figures."""
    cfg = tyro.cli(ControllerConfig, args=shlex.split(args))
    skr = SkrConfig(num_keypoints=7)
    rows = [lockstep_walk(n, kin, cfg, lead_s, tail_s, skr) for n in WALK_NAMES]
    joint = [r["joint_err_rad"] for r in rows]
    tcp = [r["tcp_err_mm"] for r in rows]
    end = [r["end_err_m"] for r in rows]
    yaw = max(r["yaw_err_deg"] for r in rows)
    return {
        "args": args,
        "falls": sum(r["fell"] for r in rows),
        "joint_err_rad": joint,
        "tcp_err_mm": tcp,
        "end_err_m": end,
        "end_err_m_median": round(float(np.median(end)), 4),
        "yaw_err_deg_max": yaw,
        "tracking_met": max(joint) <= 0.08 and max(tcp) <= 30.0,
        "end_met": float(np.median(end)) <= 0.3 and max(end) <= 0.6 and yaw <= 10.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument(
        "--settings",
        nargs="*",
        default=list(DEFAULT_SETTINGS),
        help='controller flags per setting, each one string ("" for the defaults)',
    )
    ap.add_argument("--lead-s", type=float, default=4.0)
    ap.add_argument("--tail-s", type=float, default=2.0)
    a = ap.parse_args()
    kin = G1Kinematics()
    out, t0 = [], time.monotonic()
    for i, args in enumerate(a.settings):
        r = run_setting(args, kin, a.lead_s, a.tail_s)
        out.append(r)
        eta = (time.monotonic() - t0) / (i + 1) * (len(a.settings) - i - 1)
        print(
            f"{args or '(defaults)':<50} joint max {max(r['joint_err_rad']):.4f} rad  "
            f"TCP {min(r['tcp_err_mm']):.1f}-{max(r['tcp_err_mm']):.1f} mm  "
            f"end {r['end_err_m_median']:.3f} / {max(r['end_err_m']):.3f} m  "
            f"yaw {r['yaw_err_deg_max']:.1f} deg  tracking {r['tracking_met']}  "
            f"end {r['end_met']}  (ETA {eta:.0f} s)",
            flush=True,
        )
    print(json.dumps({"settings": out}), flush=True)


if __name__ == "__main__":
    main()
