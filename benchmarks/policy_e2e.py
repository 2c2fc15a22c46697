"""Deployment chain end to end on loopback: figures of a ~30 s run.

The chain of ``tests/test_policy_e2e.py`` (every service a process on one Zenoh router:
robot sim, wrist cameras, policy with a tiny gentle CNN checkpoint, retarget in
deployment mode, TWIST2 controller), run for ``--duration-s`` after the first chunk:

- camera pair rate and render time (the cameras' heartbeat);
- chunk rate, and observation → chunk latency (chunk received − its observation stamp,
  the rendered RobotState's stamp) beside the policy's own inference time;
- chunk step → reference latency (reference received − its stamp, the step's due time;
  negative would be early) and the share of references on chunk step stamps;
- the controller's modes and reference rate; whether the robot stayed up (pelvis height
  of every chunk's query-time pelvis, the controller's fall fault).

Priorities (``--rt``, default on, as in ``benchmarks/controller_tracking.py``): controller
SCHED_FIFO 50, robot bridge 45, retarget and policy 30, cameras 20 (``chrt -f``): on 2
cores shared with other work a process at normal priority is starved for seconds, and the
G1 then falls for want of references or state, whatever the chain's logic does.

Run: ``python benchmarks/policy_e2e.py [--duration-s 30] [--no-rt]``; the last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported

import numpy as np  # noqa: E402

from benchmarks.harness import router  # noqa: E402
from common.bus import BusConfig  # noqa: E402
from tests.test_policy_e2e import Chain, Observer, step_stamp_match, write_gentle_checkpoint  # noqa: E402

PRIO = {"controller": 50, "robot": 45, "retarget": 30, "policy": 30, "cameras": 20}


def pct(values, q: float) -> float:
    return round(float(np.percentile(values, q)), 2) if len(values) else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--duration-s", type=float, default=30.0)
    parser.add_argument("--camera-rate-hz", type=float, default=15.0)
    parser.add_argument("--executed-steps", type=int, default=16)
    parser.add_argument("--no-rt", action="store_true", help="every process at normal priority")
    args = parser.parse_args()
    with router() as endpoint, tempfile.TemporaryDirectory() as tmp:
        bus = BusConfig(robot_id="bench", connect=(endpoint,))
        ckpt = write_gentle_checkpoint(Path(tmp) / "gentle.pt")
        obs = Observer(bus)
        chain = Chain(
            bus,
            Path(tmp),
            ckpt,
            camera_rate_hz=args.camera_rate_hz,
            executed_steps=args.executed_steps,
        )
        if not args.no_rt:
            for name, prio in PRIO.items():
                chain.commands[name] = ["chrt", "-f", str(prio), *chain.commands[name]]
        t_start = time.monotonic()
        chain.start()
        try:
            if not obs.wait(lambda: bool(obs.chunks) or chain.dead(), 90):
                raise SystemExit(f"no chunk within 90 s\n{chain.logs()}")
            t_up = time.monotonic() - t_start
            t0_ns = obs.chunks[0][0]
            obs.wait(lambda: bool(chain.dead()), args.duration_s)
            t1_ns = time.time_ns()
            with obs.lock:
                chunks = [(r, c) for r, c in obs.chunks if r >= t0_ns]
                refs = [(r, s) for r, s in obs.references if r >= t0_ns]
                matched, total = step_stamp_match(obs)
                beats = {k: list(v) for k, v in obs.beats.items()}
            dead = chain.dead()
        finally:
            chain.close()
            obs.close()
            logs = chain.logs()
    span_s = (t1_ns - t0_ns) * 1e-9
    obs_to_chunk = [(r - c.stamp_ns) * 1e-6 for r, c in chunks]
    step_to_ref = [(r - s) * 1e-6 for r, s in refs]
    kept = [c.pos_m.shape[0] for _, c in chunks]
    pelvis_z = [float(c.pelvis_pos_m[2]) for _, c in chunks]
    ctl = [b for b in beats.get("controller", []) if b.state != "stopped"]
    ctl_modes = sorted({b.state for b in ctl})
    falls = max((b.errors.get("fall", 0) for b in ctl), default=0)
    cams = [b for b in beats.get("cameras", []) if b.state == "running"]
    policy = [b for b in beats.get("policy", []) if b.state in ("running", "stale", "refused")]
    retarget = [b for b in beats.get("retarget", []) if b.state != "stopped"]
    robot = [b for b in beats.get("robot", []) if b.state == "running"]
    ctl_active = [b for b in ctl if b.state == "active"]
    result = {
        "duration_s": round(span_s, 1),
        "startup_s": round(t_up, 1),
        "services_died": dead,
        "camera_pair_rate_hz": round(
            float(np.median([b.rates_hz.get("pairs", 0) for b in cams[2:]] or [0])), 1
        ),
        "camera_render_pair_ms_p50": round(
            cams[-1].latencies_ms.get("render_pair_p50", float("nan")), 1
        )
        if cams
        else None,
        "camera_state_to_publish_ms_p50": round(
            cams[-1].latencies_ms.get("state_to_publish_p50", float("nan")), 1
        )
        if cams
        else None,
        "chunks": len(chunks),
        "chunk_rate_hz": round(len(chunks) / span_s, 2),
        "executed_horizon_hz": round(30.0 / args.executed_steps, 2),
        "obs_to_chunk_ms_p50": pct(obs_to_chunk, 50),
        "obs_to_chunk_ms_p99": pct(obs_to_chunk, 99),
        "policy_inference_ms": round(policy[-1].latencies_ms.get("inference", float("nan")), 1)
        if policy
        else None,
        "policy_refused": policy[-1].info.get("refused") if policy else None,
        "policy_refusals": policy[-1].errors if policy else None,
        "steps_kept_per_chunk_p50": pct(kept, 50),
        "references": len(refs),
        "reference_rate_hz": round(len(refs) / span_s, 1),
        "references_on_step_stamps": round(matched / total, 3) if total else 0.0,
        "step_to_reference_ms_p50": pct(step_to_ref, 50),
        "step_to_reference_ms_p99": pct(step_to_ref, 99),
        "retarget_errors": retarget[-1].errors if retarget else None,
        "retarget_last_error": next((b.last_error for b in reversed(retarget) if b.last_error), ""),
        "retarget_flagged_limited_held": [
            retarget[-1].info.get(k) for k in ("flagged", "limited", "held")
        ]
        if retarget
        else None,
        "retarget_flagged_share": round(
            retarget[-1].info.get("flagged", 0) / max(retarget[-1].info.get("published", 1), 1), 3
        )
        if retarget
        else None,
        "controller_modes": ctl_modes,
        "controller_final_mode": ctl[-1].state if ctl else None,
        "controller_active_share": round(len(ctl_active) / len(ctl), 2) if ctl else 0.0,
        "controller_reference_rate_hz": round(
            float(np.median([b.rates_hz.get("reference", 0) for b in ctl_active] or [0])), 1
        ),
        "controller_faults": ctl[-1].errors if ctl else None,
        "sim_rtf": round(robot[-1].info.get("sim_rtf", float("nan")), 3) if robot else None,
        "pelvis_z_min_m": round(min(pelvis_z), 3) if pelvis_z else None,
        "pelvis_z_first_last_m": [round(pelvis_z[0], 3), round(pelvis_z[-1], 3)]
        if pelvis_z
        else None,
        "robot_stayed_up": bool(pelvis_z) and min(pelvis_z) > 0.5 and not falls,
        "controller_overruns": ctl[-1].errors.get("overrun") if ctl else None,
        "rt": not args.no_rt,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    for key, value in result.items():
        print(f"{key:34s} {value}")
    if dead:
        print(logs, file=sys.stderr)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
