"""The bridge's standby taking over from a controller that stops, in lockstep with the sim G1.

For each motion the controller (TWIST2) drives the G1 until a stop time (mid-motion),
then its commands stop; after the bridge's 0.1 s hold timeout the standby engages and
holds for ``--seconds``. Per motion: ticks from the controller's last command to the
standby's first, lowest pelvis height in the first second after the stop and overall,
largest tilt, the first standby command's largest joint step from the last controller
command, and the standby's tracker cost per tick (observe while the controller drives,
step while engaged). Peer figure from the same run: the first-command step of a cold
standby (no ``observe`` before the takeover).

A motion is held when the standby ran the whole hold without a fault, the pelvis never went below
the standby's fall height and stands above 0.7 m at the end (a stop mid-crouch starts at ~0.57 m).
Last line: JSON with ``held`` (motions held / run), ``ticks_to_standby``, ``min_height_m``,
``max_first_step_rad``, ``observe_ms_p99``, ``step_ms_p99``, the load average and the same figures
per motion under ``runs``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from services.robot.mujoco_sim import MujocoSimRobot, SimConfig
from services.robot.standby import Standby
from tests.test_standby import DT_S, run_handover

#: (motion, controller stop time [s]): a stand, mid-stride, mid-turn, mid-crouch, mid-reach.
CASES = (("stand", 4.0), ("walk", 3.0), ("turn", 3.5), ("crouch", 4.5), ("reach", 2.5))


def one(standby: Standby, name: str, stop_at_s: float, seconds: float, warm: bool) -> dict:
    standby.disengage()
    assert standby.tracker is not None  # main() builds the default, enabled standby
    standby.tracker.reset()
    with MujocoSimRobot(SimConfig(mode="lockstep", table=False)) as robot:
        h = run_handover(robot, name, stop_at_s, standby, seconds, warm=warm)
    first = (
        np.abs(h.standby_cmds[0].q_des - h.last_controller.q_des).max()
        if h.standby_cmds
        else float("nan")
    )
    n1 = round(1.0 / DT_S)
    return {
        # held: no fault for the whole hold, never below the standby's fall height, standing at the
        # end
        "held": h.fault is None
        and len(h.standby_cmds) == round(seconds / DT_S)
        and bool(h.height_m.min() > standby.cfg.fall_height_m and h.height_m[-1] > 0.7),
        "fault": h.fault,
        "ticks_to_standby": h.ticks_to_standby,
        "min_height_handover_m": round(float(h.height_m[:n1].min()), 4),
        "min_height_m": round(float(h.height_m.min()), 4),
        "max_tilt_rad": round(float(h.tilt_rad.max()), 4),
        "first_step_rad": round(float(first), 4),
        "observe_ms_p50": round(float(np.percentile(h.observe_s, 50)) * 1e3, 3) if warm else None,
        "observe_ms_p99": round(float(np.percentile(h.observe_s, 99)) * 1e3, 3) if warm else None,
        "step_ms_p50": round(float(np.percentile(h.step_s, 50)) * 1e3, 3),
        "step_ms_p99": round(float(np.percentile(h.step_s, 99)) * 1e3, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument(
        "--seconds", type=float, default=5.0, help="standby hold per motion [s of sim time]"
    )
    args = ap.parse_args()
    load0 = [round(x, 2) for x in os.getloadavg()]
    standby = Standby()
    runs = {}
    for name, stop_at_s in CASES:
        r = one(standby, name, stop_at_s, args.seconds, warm=True)
        r["cold_first_step_rad"] = one(standby, name, stop_at_s, 0.1, warm=False)["first_step_rad"]
        runs[name] = r
        print(
            f"{name:7s} stop {stop_at_s:.1f} s: held {r['held']} ticks {r['ticks_to_standby']} min"
            f" h {r['min_height_m']:.3f} m (1st s {r['min_height_handover_m']:.3f}) tilt"
            f" {r['max_tilt_rad']:.3f} first step {r['first_step_rad']:.3f} rad (cold"
            f" {r['cold_first_step_rad']:.3f}) observe p99 {r['observe_ms_p99']:.2f} ms step p99"
            f" {r['step_ms_p99']:.2f} ms",
            flush=True,
        )
    out = {
        "held": f"{sum(r['held'] for r in runs.values())}/{len(runs)}",
        "ticks_to_standby": max(r["ticks_to_standby"] for r in runs.values()),
        "min_height_m": min(r["min_height_m"] for r in runs.values()),
        "max_first_step_rad": max(r["first_step_rad"] for r in runs.values()),
        "observe_ms_p99": max(r["observe_ms_p99"] for r in runs.values()),
        "step_ms_p99": max(r["step_ms_p99"] for r in runs.values()),
        "load_before": load0,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "runs": runs,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
