"""SKR per-frame solve time along a continuous trajectory, one thread, with the GMR-style baseline.

Budget (ARCHITECTURE.md): SKR K5 <= 0.5 ms median and <= 1.5 ms p99 per frame;
the mink GMR-style baseline, timed in the same run, must be >= 3x slower. Also reports
temporal consistency: the largest joint step between consecutive frames.

The trajectory is :func:`common.kinematics.smooth_stance_trajectory` (20 s at 90 Hz:
crouch cycles, turning root, waist and arms moving), turned into human keypoints by the
inverse leg scaling; each frame goes through the whole ``retarget()`` (validation, leg
scaling, alignment, two IK stages), warm-started from the previous frame. Garbage
collection stays on, as in the service.

Run: ``.venv/bin/python -m benchmarks.skr_speed`` (prints a table, then one JSON line).
"""

from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from common.g1 import K5, K7  # noqa: E402
from common.kinematics import G1Kinematics, smooth_stance_trajectory  # noqa: E402
from services.retarget import SkrConfig, SkrRetargeter, human_from_robot_poses  # noqa: E402
from services.retarget.gmr import GmrConfig, GmrRetargeter  # noqa: E402

N_FRAMES = 1800  # 20 s at 90 Hz
WARMUP = 20
#: Bound on the largest joint step between consecutive 90 Hz frames [rad]: 13.5 rad/s, below
#: every G1 actuator's velocity limit (20-37 rad/s) and far below an IK branch flip (>= 1 rad).
MAX_JOINT_STEP_RAD = 0.15


def run(retargeter, frames, q0):
    retargeter.reset(q0)
    times, cpu, qs, res, iters = [], [], [], [], []
    for f in frames:
        c = time.thread_time()
        t = time.perf_counter()
        r = retargeter.retarget(f)
        times.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
        qs.append(r.q)
        res.append(r.pos_residual_m.max())
        iters.append(sum(r.iterations))
    ms = np.array(times[WARMUP:]) * 1e3
    cpu_ms = np.array(cpu[WARMUP:]) * 1e3
    qs = np.array(qs)
    return {
        "cpu_median_ms": float(np.median(cpu_ms)),
        "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "iters": float(np.mean(iters)),
        "res_max_mm": float(np.max(res) * 1e3),
        "res_median_mm": float(np.median(res) * 1e3),
        "max_step": float(np.abs(np.diff(qs[:, 7:], axis=0)).max()),
    }


def main() -> None:
    argparse.ArgumentParser(  # no options: --help prints what it measures
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    kin = G1Kinematics()
    traj = smooth_stance_trajectory(kin, N_FRAMES)
    frames = {
        k: [human_from_robot_poses(kin.keypoint_poses(q, lay)) for q in traj]
        for k, lay in ((5, K5), (7, K7))
    }
    run(
        SkrRetargeter(SkrConfig(num_keypoints=5), kin), frames[5][:300], traj[0]
    )  # warm-up pass, not reported
    rows = {
        "SKR K5": run(SkrRetargeter(SkrConfig(num_keypoints=5), kin), frames[5], traj[0]),
        "SKR K7": run(SkrRetargeter(SkrConfig(num_keypoints=7), kin), frames[7], traj[0]),
        # GMR scales every body isotropically; leg_scale=1 gives it the unscaled robot targets
        # so that it tracks the same motion (its timing does not depend on the scale).
        "GMR-style (mink) K5": run(
            GmrRetargeter(GmrConfig(num_keypoints=5, leg_scale=1.0), kin),
            [human_from_robot_poses(kin.keypoint_poses(q, K5), leg_scale=1.0) for q in traj],
            traj[0],
        ),
    }
    input_step = float(np.abs(np.diff(traj[:, 7:], axis=0)).max())
    print(f"{N_FRAMES} frames at 90 Hz, warm start, one thread, first {WARMUP} frames not timed")
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (other processes inflate"
        " wall time; CPU time of this thread shown too)"
    )
    print(
        f"{'retargeter':<22}{'median ms':>10}{'p99 ms':>9}{'max ms':>9}{'cpu med':>9}"
        f"{'cpu p99':>9}{'iters':>7}"
        f"{'res med mm':>11}{'res max mm':>11}{'max step rad':>13}"
    )
    for name, r in rows.items():
        print(
            f"{name:<22}{r['median_ms']:>10.3f}{r['p99_ms']:>9.3f}{r['max_ms']:>9.3f}{r['cpu_median_ms']:>9.3f}"
            f"{r['cpu_p99_ms']:>9.3f}{r['iters']:>7.2f}"
            f"{r['res_median_mm']:>11.3f}{r['res_max_mm']:>11.2f}{r['max_step']:>13.3f}"
        )
    k5, k7, base = rows["SKR K5"], rows["SKR K7"], rows["GMR-style (mink) K5"]
    speedup = base["median_ms"] / k5["median_ms"]
    print(
        f"baseline / SKR K5 median: {speedup:.1f}x (needs >= 3x); input's own max joint step"
        f" {input_step:.3f} rad, bound {MAX_JOINT_STEP_RAD} rad"
    )
    checks = {
        "k5_median": k5["median_ms"] <= 0.5,
        "k5_p99": k5["p99_ms"] <= 1.5,
        "speedup": speedup >= 3.0,
        "joint_step": max(k5["max_step"], k7["max_step"]) < MAX_JOINT_STEP_RAD,
    }
    print("budgets: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in checks.items()))
    print(
        json.dumps(
            {
                **{
                    f"{tag}_{k}": round(r[k], 4)
                    for tag, r in (("k5", k5), ("k7", k7), ("baseline", base))
                    for k in ("median_ms", "p99_ms")
                },
                "k5_cpu_median_ms": round(k5["cpu_median_ms"], 4),
                "k5_cpu_p99_ms": round(k5["cpu_p99_ms"], 4),
                "k7_cpu_median_ms": round(k7["cpu_median_ms"], 4),
                "baseline_cpu_median_ms": round(base["cpu_median_ms"], 4),
                "load_avg": round(os.getloadavg()[0], 2),
                "speedup": round(speedup, 2),
                "max_joint_step_rad": round(max(k5["max_step"], k7["max_step"]), 4),
                "max_joint_step_bound_rad": MAX_JOINT_STEP_RAD,
                "input_max_joint_step_rad": round(input_step, 4),
                "k5_res_max_mm": round(k5["res_max_mm"], 3),
                "n_frames": N_FRAMES,
                "budgets_met": all(checks.values()),
            }
        )
    )


if __name__ == "__main__":
    main()
