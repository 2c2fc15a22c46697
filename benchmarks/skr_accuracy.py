"""SKR accuracy on forward-kinematics targets of random feasible G1 stances, with the GMR-style
baseline.

Acceptance: targets from FK of >= 1,000 random feasible configurations (both
feet flat on z = 0, standing to deep crouch, random waist and arms; see
:func:`common.kinematics.random_stance`), turned into human keypoints by the inverse leg
scaling (:func:`services.retarget.human_from_robot_poses`: the human's legs are 1/λ_leg
longer and the human stands on the floor). The full ``retarget()`` pipeline (leg scaling,
floor/xy alignment, two-stage IK) must bring the robot's pelvis and feet within 5 mm
(median), its TCPs within 10 mm and 5° (median), with no joint-limit violation.

Every frame is an independent **cold start** from the nominal standing pose (the hard
case; online SKR warm-starts from the previous frame), so the iteration caps are raised
to (30, 100) here, and the heading alignment is off (``align_yaw=False``: each stance's
random heading is part of the target; aligned, every cold start would be turned onto the
nominal heading); everything else is the default :class:`SkrConfig`. The GMR-style
baseline gets the same human keypoints, its own isotropic scaling (0.75 for every body)
and GMR's loop with its iteration cap raised to 100 for the cold start; it runs on the
first 200 frames only to keep the run short.

Run: ``.venv/bin/python -m benchmarks.skr_accuracy`` (prints a table, then one JSON line).
"""

from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from common.g1 import K5, POS_LOWER, POS_UPPER  # noqa: E402
from common.geometry import rotation_angle  # noqa: E402
from common.kinematics import G1Kinematics, random_stance  # noqa: E402
from services.retarget import SkrConfig, SkrRetargeter, human_from_robot_poses  # noqa: E402
from services.retarget.gmr import GmrConfig, GmrRetargeter  # noqa: E402

N_FRAMES = 1000
N_BASELINE = 200
SEED = 2024
#: The errors reported per retargeter: median (and p90) over the frames' keypoints.
ERRORS = ("pelvis_mm", "feet_mm", "tcp_mm", "tcp_deg")


def evaluate(retargeter, truths, kin) -> dict:
    pelvis, feet, tcp, tcp_deg, violations, iters, times = [], [], [], [], 0, [], []
    for truth in truths:
        retargeter.reset()
        t = time.perf_counter()
        r = retargeter.retarget(human_from_robot_poses(truth))
        times.append(time.perf_counter() - t)
        robot = kin.keypoint_poses(r.q, K5)
        err = np.linalg.norm(robot[:, :3, 3] - truth[:, :3, 3], axis=1) * 1e3
        pelvis.append(err[0])
        feet.extend(err[1:3])
        tcp.extend(err[3:5])
        tcp_deg.extend(np.degrees(rotation_angle(robot[3:5, :3, :3], truth[3:5, :3, :3])))
        j = r.q[7:]
        violations += int(np.any(j < POS_LOWER - 1e-9) or np.any(j > POS_UPPER + 1e-9))
        iters.append(sum(r.iterations))
    out = {
        "n": len(truths),
        "limit_violations": violations,
        "iters": float(np.mean(iters)),
        "ms": float(np.median(times) * 1e3),
    }
    for name, v in zip(ERRORS, (pelvis, feet, tcp, tcp_deg), strict=True):
        out[name] = float(np.median(v))
        out[name + "_p90"] = float(np.percentile(v, 90))
    return out


def main() -> None:
    argparse.ArgumentParser(  # no options: --help prints what it measures
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    t0 = time.perf_counter()
    kin = G1Kinematics()
    rng = np.random.default_rng(SEED)
    stances = [random_stance(kin, rng) for _ in range(N_FRAMES)]
    truths = [kin.keypoint_poses(q, K5) for q in stances]
    heights = np.array([q[2] for q in stances])
    skr_config = SkrConfig(max_iters=(30, 100), align_yaw=False)
    skr = evaluate(SkrRetargeter(skr_config, kin), truths, kin)
    base = evaluate(GmrRetargeter(GmrConfig(max_iter=100), kin), truths[:N_BASELINE], kin)
    print(
        f"{N_FRAMES} random stances (pelvis height {heights.min():.2f}-{heights.max():.2f} m), cold"
        f" start each; baseline on the first {N_BASELINE}"
    )
    print(
        f"{'retargeter':<20}{'n':>6}{'pelvis mm':>11}{'feet mm':>9}{'TCP mm':>9}{'TCP deg':>9}"
        f"{'(p90 TCP mm)':>14}{'limit viol':>11}{'iters':>7}{'ms':>7}"
    )
    for name, r in (("SKR K5", skr), ("GMR-style (mink)", base)):
        print(
            f"{name:<20}{r['n']:>6}{r['pelvis_mm']:>11.3f}{r['feet_mm']:>9.3f}{r['tcp_mm']:>9.3f}"
            f"{r['tcp_deg']:>9.3f}{r['tcp_mm_p90']:>14.2f}{r['limit_violations']:>11}{r['iters']:>7.1f}"
            f"{r['ms']:>7.2f}"
        )
    checks = {
        "pelvis": skr["pelvis_mm"] <= 5,
        "feet": skr["feet_mm"] <= 5,
        "tcp": skr["tcp_mm"] <= 10,
        "tcp_deg": skr["tcp_deg"] <= 5,
        "limits": skr["limit_violations"] == 0,
    }
    print(
        "acceptance: "
        + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in checks.items())
        + f"; runtime {time.perf_counter() - t0:.0f} s"
    )
    print(
        json.dumps(
            {
                **{k: round(skr[k], 4) for k in ERRORS},
                "tcp_mm_p90": round(skr["tcp_mm_p90"], 3),
                "pelvis_mm_p90": round(skr["pelvis_mm_p90"], 3),
                "limit_violations": skr["limit_violations"],
                **{f"baseline_{k}": round(base[k], 3) for k in ERRORS},
                "baseline_limit_violations": base["limit_violations"],
                "n_frames": N_FRAMES,
                "n_baseline_frames": N_BASELINE,
                "accepted": all(checks.values()),
            }
        )
    )


if __name__ == "__main__":
    main()
