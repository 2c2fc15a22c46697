"""Keypoints published → reference received, over a real Zenoh bus (budget: p99 ≤ 5 ms).

Three processes on loopback: a Zenoh router, the retarget service
(``python -m services.retarget``) and this script, which publishes K5 keypoint frames at
90 Hz (a standing operator swaying and reaching), subscribes to the references and
matches them to the frames by ``stamp_ns`` (the service stamps a reference with its
keypoint frame's stamp). Latency = receive wall time − send wall time, same host.

    .venv/bin/python -m benchmarks.bus_latency [--duration 60] [--rate 90]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np

from benchmarks.harness import loopback_endpoint, spawn, start_router, stop_processes
from common.bus import Bus, BusConfig
from common.g1 import K5
from common.geometry import quat_from_mat
from common.kinematics import G1Kinematics
from common.messages import KeypointFrame, Reference, now_ns
from common.realtime import Ticker
from common.topics import HEARTBEAT, KEYPOINTS, REFERENCE


def human_trajectory(n: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 5, 3) positions and (n, 5, 4) quats: standing, swaying the pelvis, reaching with both
    hands."""
    kin = G1Kinematics()
    poses = kin.keypoint_poses(kin.standing_configuration(), K5)
    base = poses[:, :3, 3].copy()
    for i in (1, 2):  # human legs are 1/λ_leg longer
        base[i, 2] = base[0, 2] + (base[i, 2] - base[0, 2]) / 0.75
    t = np.arange(n)[:, None] / rate_hz
    pos = np.repeat(base[None], n, axis=0)
    pos[:, 0, 1] += 0.03 * np.sin(2 * np.pi * 0.3 * t[:, 0])
    pos[:, 3] += 0.08 * np.sin(2 * np.pi * 0.5 * t) * np.array([1.0, 0.3, 0.8])
    pos[:, 4] += 0.08 * np.sin(2 * np.pi * 0.4 * t + 1.0) * np.array([1.0, -0.3, 0.8])
    quat = np.repeat(quat_from_mat(poses[:, :3, :3])[None], n, axis=0)
    return pos, quat


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="publishing time [s]")
    parser.add_argument("--rate", type=float, default=90.0, help="keypoint rate [Hz]")
    args = parser.parse_args()
    sys.setswitchinterval(
        0.0005
    )  # this process also receives in Zenoh's thread: keep its GIL waits short

    endpoint = loopback_endpoint()
    procs = [start_router(endpoint)]
    procs.append(
        spawn(
            "services.retarget",
            "--bus.connect",
            endpoint,
            "--bus.robot-id",
            "bench",
            env={"OMP_NUM_THREADS": "1"},
            stdout=None,
        )
    )
    n = int(args.duration * args.rate)
    pos, quat = human_trajectory(n, args.rate)
    sent_at: dict[int, int] = {}
    latencies_ms: list[float] = []
    index: list[int] = []
    lock = threading.Lock()

    def on_reference(ref: Reference) -> None:
        t = now_ns()
        with lock:
            i = sent_at.pop(ref.stamp_ns, None)
            if i is not None:
                latencies_ms.append((t - ref.stamp_ns) * 1e-6)
                index.append(i)

    try:
        with Bus(BusConfig(robot_id="bench", connect=(endpoint,)), "bench_operator") as bus:
            bus.subscriber(REFERENCE, callback=on_reference)
            beats = bus.subscriber(HEARTBEAT, service="retarget")
            pub = bus.publisher(KEYPOINTS)
            if not beats.wait(30.0):
                raise SystemExit("the retarget service did not come up within 30 s")
            valid = np.ones(5, bool)
            ticker = Ticker(1.0 / args.rate, spin_s=0.0)
            for i in range(n):
                ticker.wait()
                stamp = now_ns()
                with lock:
                    sent_at[stamp] = i
                pub.put(KeypointFrame(stamp_ns=stamp, pos_m=pos[i], quat=quat[i], valid=valid))
                if i % int(args.rate * 10) == 0:
                    print(f"  {i / args.rate:5.0f} s  sent {i}", flush=True)
            time.sleep(1.0)
            beat = beats.drain()[-1] if beats.received else None
    finally:
        stop_processes(reversed(procs))

    lat = np.asarray(latencies_ms)
    idx = np.asarray(index)
    slow = idx[lat > 5.0]
    if len(slow):
        print(
            f"frames over 5 ms: {len(slow)} at t = {np.round(slow[:20] / args.rate, 2).tolist()} s"
        )
    received = len(lat)
    print(f"keypoints sent {n}, references received {received}, dropped {n - received}")
    if received:
        print(
            f"latency  median {np.median(lat):.2f} ms   p99 {np.percentile(lat, 99):.2f} ms   "
            f"max {lat.max():.2f} ms   (budget p99 <= 5 ms)"
        )
    if beat is not None:
        print(
            f"service errors {beat.errors}  solve p50"
            f" {beat.latencies_ms.get('solve_p50', 0):.2f} ms"
        )
    print(
        json.dumps(
            {
                "bench": "bus_latency",
                "sent": n,
                "received": received,
                "dropped": n - received,
                "median_ms": round(float(np.median(lat)), 3) if received else None,
                "p99_ms": round(float(np.percentile(lat, 99)), 3) if received else None,
                "max_ms": round(float(lat.max()), 3) if received else None,
                "rate_hz": args.rate,
                "duration_s": args.duration,
            }
        )
    )


if __name__ == "__main__":
    main()
