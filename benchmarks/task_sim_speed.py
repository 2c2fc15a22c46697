"""How fast the task world simulates and renders.

On one task instance (``--task``, ``--seed``) of the robot simulator with its grippers:

- wrist render [ms per frame], median and p99, at 224×224 and at the policy's image size
  (``PolicyConfig.image_size``), through the robot cameras' scene
  (:class:`services.robot.cameras.WristCameraScene`: pose from ``sim_qpos``, pinhole
  render, fisheye remap); the peer figure draws the G1's visual meshes as well;
- physics step [µs], the G1 holding its pose, with grippers and the task's objects, and
  the peer without either (the bare G1 on the floor);
- lockstep real-time factor of one task episode (``--episode-s`` of sim time): TWIST2
  holding a standing reference, the physics, and both wrist cameras rendered at
  ``--camera-hz`` from the state, as fast as the CPU allows (sim seconds per wall second).

Targets: ≤ 5 ms per 224×224 frame, lockstep factor ≥ 2. Print the load with the figures:
the machine is shared.

    .venv/bin/python -m benchmarks.task_sim_speed [--task pick_place] [--seed 0]

Last line: one JSON object with ``render_ms``, ``render_ms_p99``, ``lockstep_rtf`` and the
rest of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402


def _stats_ms(values_s: list[float]) -> tuple[float, float]:
    ms = np.asarray(values_s) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 99))


def render_ms(sim, size_px: int, frames: int, robot_visual: bool = False) -> tuple[float, float]:
    """(median, p99) [ms] of one wrist frame of ``sim``'s world at ``size_px``."""
    from services.robot.cameras import SceneConfig, WristCameraScene
    from services.robot.mujoco_sim import MujocoSimRobot

    scene = WristCameraScene(SceneConfig(sim=sim, size_px=size_px, robot_visual=robot_visual))
    try:
        with MujocoSimRobot(sim) as robot:
            scene.set_state(robot.read_state())
        times = []
        for k in range(frames + 5):
            t0 = time.perf_counter()
            scene.render(("left", "right")[k % 2])
            times.append(time.perf_counter() - t0)
        return _stats_ms(times[5:])
    finally:
        scene.close()


def step_us(sim, steps: int) -> float:
    """Mean physics step [µs] of ``sim`` holding its initial pose."""
    from services.robot.mujoco_sim import MujocoSimRobot

    with MujocoSimRobot(sim) as robot:
        robot.advance(0.1)  # settle the contacts
        t0 = time.perf_counter()
        robot.advance(steps * sim.physics_dt_s)
        return (time.perf_counter() - t0) / steps * 1e6


def lockstep_episode(sim, episode_s: float, camera_hz: float) -> dict:
    """TWIST2 standing in ``sim``'s world with both cameras at ``camera_hz``, in lockstep."""
    from services.capture.synthetic import motion
    from services.controller import ControllerConfig
    from services.controller.loop import LOCKSTEP_T0_NS, run_lockstep
    from services.robot.cameras import SceneConfig, WristCameraScene
    from services.robot.mujoco_sim import MujocoSimRobot

    cfg = ControllerConfig()
    stand = motion("stand")
    scene = WristCameraScene(SceneConfig(sim=sim))
    frames = {"n": 0, "s": 0.0}
    try:
        with MujocoSimRobot(sim) as robot:

            def on_tick(k: int, *_: object) -> None:
                if int((k + 1) * cfg.dt_s * camera_hz) > int(k * cfg.dt_s * camera_hz):
                    t0 = time.perf_counter()
                    scene.set_state(robot.read_state())
                    for side in ("left", "right"):
                        scene.render(side)
                    frames["s"] += time.perf_counter() - t0
                    frames["n"] += 1

            t0 = time.perf_counter()
            result = run_lockstep(
                robot,
                lambda t: stand.at(t, stamp_ns=LOCKSTEP_T0_NS + int(t * 1e9), seq=round(t * 50)),
                episode_s,
                cfg,
                on_tick=on_tick,
            )
            wall = time.perf_counter() - t0
    finally:
        scene.close()
    return {
        "lockstep_rtf": episode_s / wall,
        "lockstep_wall_s": wall,
        "camera_pairs": frames["n"],
        "camera_share": frames["s"] / wall,
        "fell": bool(result.fell),
    }


def main() -> None:
    from services.policy.config import PolicyConfig
    from world.g1_sim import SimConfig

    ap = argparse.ArgumentParser(description="task world sim and render speed")
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=200, help="frames per render figure")
    ap.add_argument("--steps", type=int, default=2000, help="physics steps per step figure")
    ap.add_argument("--episode-s", type=float, default=10.0)
    ap.add_argument("--camera-hz", type=float, default=30.0)
    args = ap.parse_args()

    sim = SimConfig(task=args.task, task_seed=args.seed)
    bare = SimConfig(grippers=False, table=False)
    load = [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    out: dict = {"task": args.task, "seed": args.seed, "loadavg_start": load}
    sizes = sorted({224, PolicyConfig().image_size})
    for size in sizes:
        med, p99 = render_ms(sim, size, args.frames)
        out[f"render_ms_{size}"], out[f"render_ms_p99_{size}"] = med, p99
        print(f"wrist render {size}x{size}: median {med:.2f} ms, p99 {p99:.2f} ms")
    med, p99 = render_ms(sim, 224, max(20, args.frames // 10), robot_visual=True)
    out["render_ms_224_robot_meshes"] = med
    print(f"  peer, with the G1's visual meshes drawn: median {med:.2f} ms, p99 {p99:.2f} ms")
    out["step_us"] = step_us(sim, args.steps)
    out["step_us_bare_g1"] = step_us(bare, args.steps)
    print(
        f"physics step with grippers and {args.task} objects: {out['step_us']:.1f} us "
        f"(bare G1: {out['step_us_bare_g1']:.1f} us)"
    )
    ep = lockstep_episode(sim, args.episode_s, args.camera_hz)
    out.update(ep)
    print(
        f"lockstep episode {args.episode_s:.0f} s, TWIST2 + physics + {ep['camera_pairs']} camera "
        f"pairs at {args.camera_hz:.0f} Hz: real-time factor {ep['lockstep_rtf']:.2f} "
        f"(cameras {100 * ep['camera_share']:.0f} % of the wall time, fell: {ep['fell']})"
    )
    out["render_ms"] = out["render_ms_224"]
    out["render_ms_p99"] = out["render_ms_p99_224"]
    out["loadavg_end"] = [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    print(f"load average {load} -> {out['loadavg_end']} (2 cores)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
