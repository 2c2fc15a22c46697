"""The base estimator in the loop: the controller with the sim's ground truth hidden.

Scripted human keypoints → SKR → TWIST2 → the MuJoCo G1 in lockstep (no bus), each
motion twice: with the sim's true base pose in the state (``base_truth=True``) and with
it hidden (``SimConfig(base_truth=False)``: the state's ``base_*`` are the leg-odometry
estimate of :mod:`common.base_estimator`, what the controller's drift correction, fall
check and start blend then use). Motions: the SKR ``tour`` (walk 2 m, turn 90°, crouch,
reach) and ``walk60``, about 60 s of walking 2 m and turning back (180° in 6 steps).

Per run, against the sim's truth (``RobotState.sim_qpos``), once per control tick:
- estimator (hidden-truth runs only): ``height_rms_err_m`` and ``height_max_err_m`` of the
  pelvis height; ``height_drift_m``, the mean height error over the last 2 s minus that
  over the first 2 s; ``xy_drift_m``, the horizontal error at the end, also per metre of
  the pelvis's true path (``xy_drift_per_m``); ``vel_rms_err_m_s`` of the velocity;
- tracking (both): ``fell``, ``mean_joint_error_rad`` (controller's, while a reference is
  there), ``mean_root_drift_m`` and ``final_root_drift_m``, the horizontal distance
  between the true pelvis and the reference root, and ``final_yaw_error_rad``, true.

    .venv/bin/python -m benchmarks.base_estimator [--motions tour walk60] [--walk-s 60]

Last line: one JSON object with all figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from services.capture.demonstrator import BodyState, Demonstrator, Script
from services.capture.human_motions import STAND_PELVIS_H_M, HumanMotion
from services.controller import ControllerConfig
from services.controller.loop import run_lockstep
from services.retarget.offline import SkrTrack
from services.robot.mujoco_sim import MujocoSimRobot
from tracking.reference import yaw_from_quat


class LongWalk(HumanMotion):
    """About ``duration_s`` [s] of walking 2 m and turning back on the spot, then standing."""

    def __init__(self, duration_s: float = 60.0):
        sc = Script(replace(BodyState(), pelvis_h=STAND_PELVIS_H_M))
        sc.hold(1.5)
        while sum(s.duration_s for s in sc.segments) < duration_s - 13.0:
            sc.walk(2.0)
            sc.turn(np.pi, steps=6)
        sc.walk(2.0)
        sc.hold(2.0)
        Demonstrator.__init__(self, 5, script=sc, loop=False)
        self.name = "walk60"


def track_of(motion: str, walk_s: float = 60.0) -> SkrTrack:
    """The SKR references of ``motion``: a :class:`HumanMotion` name or ``walk60``."""
    human = LongWalk(walk_s) if motion == "walk60" else HumanMotion(motion)
    return SkrTrack(human.frames())


def lockstep_figures(track: SkrTrack, base_truth: bool, tail_s: float = 1.0) -> dict:
    """One lockstep run of ``track`` (module docstring); the figures as a dict."""
    rows: list[np.ndarray] = []

    def on_tick(k, cmd, info):
        s = robot.read_state()
        t = robot.sim_time_s
        true, d = s.sim_qpos, robot.data
        assert true is not None and d is not None  # a connected sim
        est = s.base_pos_m if s.base_pos_m is not None else np.full(3, np.nan)
        vel = s.base_lin_vel if s.base_lin_vel is not None else np.full(3, np.nan)
        ref = track.q_at(t)
        rows.append(
            np.r_[
                t,
                true[0:3],
                est,
                vel,
                d.qvel[0:3],
                ref[0:2],
                yaw_from_quat(ref[3:7]) - yaw_from_quat(true[3:7]),
            ]
        )

    with MujocoSimRobot(table=False, base_truth=base_truth) as robot:
        r = run_lockstep(
            robot,
            lambda t: track.reference_at(t, stamp_ns=int(1e9 + t * 1e9), seq=int(round(t * 50))),
            track.duration_s + tail_s,
            ControllerConfig(),
            on_tick=on_tick,
        )
    a = np.array(rows)
    t, true, est, vel, true_vel, ref_xy = (
        a[:, 0],
        a[:, 1:4],
        a[:, 4:7],
        a[:, 7:10],
        a[:, 10:13],
        a[:, 13:15],
    )
    yaw_err = np.angle(np.exp(1j * a[:, 15]))
    drift = np.linalg.norm(ref_xy - true[:, :2], axis=1)
    summary = r.summary()
    out = {
        "base_truth": base_truth,
        "duration_s": float(t[-1]),
        "fell": summary["fell"],
        "final_mode": summary["final_mode"],
        "mean_joint_error_rad": summary["mean_joint_error_rad"],
        "mean_root_drift_m": float(drift.mean()),
        "final_root_drift_m": float(drift[-1]),
        "final_yaw_error_rad": float(abs(yaw_err[-1])),
    }
    if not base_truth:
        dz = est[:, 2] - true[:, 2]
        first, last = t < t[0] + 2.0, t > t[-1] - 2.0
        xy = float(np.linalg.norm(est[-1, :2] - true[-1, :2]))
        path = float(np.linalg.norm(np.diff(true[:, :2], axis=0), axis=1).sum())
        out |= {
            "height_rms_err_m": float(np.sqrt(np.mean(dz**2))),
            "height_max_err_m": float(np.abs(dz).max()),
            "height_drift_m": float(dz[last].mean() - dz[first].mean()),
            "xy_drift_m": xy,
            "path_m": path,
            "xy_drift_per_m": xy / path if path > 0 else float("nan"),
            "vel_rms_err_m_s": float(np.sqrt(np.mean(np.sum((vel - true_vel) ** 2, axis=1)))),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--motions", nargs="+", default=["tour", "walk60"])
    ap.add_argument("--walk-s", type=float, default=60.0, help="length of walk60 [s]")
    a = ap.parse_args()
    out: dict = {"runs": []}
    for motion in a.motions:
        track = track_of(motion, a.walk_s)
        for truth in (True, False):
            t0 = time.perf_counter()
            r = {"motion": motion, **lockstep_figures(track, truth)}
            r["wall_s"] = time.perf_counter() - t0
            r["load"] = os.getloadavg()[0]
            out["runs"].append(r)
            print(
                f"{motion:7s} {'truth' if truth else 'estimate':8s}"
                f" fell={r['fell']} joint_err={r['mean_joint_error_rad']:.4f} rad"
                f" root_drift mean={r['mean_root_drift_m']:.3f}"
                f" final={r['final_root_drift_m']:.3f} m"
                f" yaw_err={r['final_yaw_error_rad']:.3f} rad",
                flush=True,
            )
            if not truth:
                print(
                    f"{'':16s} height rms={r['height_rms_err_m'] * 1e3:.1f} mm"
                    f" max={r['height_max_err_m'] * 1e3:.1f} mm"
                    f" drift={r['height_drift_m'] * 1e3:+.1f} mm"
                    f" xy_drift={r['xy_drift_m']:.3f} m over {r['path_m']:.1f} m"
                    f" vel rms={r['vel_rms_err_m_s']:.3f} m/s",
                    flush=True,
                )
    out["load"] = list(os.getloadavg())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
