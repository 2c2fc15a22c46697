"""The bridge measured on the tasks: demonstrations replayed open loop on the G1 with grippers
(issue #13, acceptance 3; the paper's SKR-vs-GMR ablation at the bridge).

For each task and seed: the robot-free demonstration (:class:`services.capture.task.TaskDemo`,
lockstep: the keypoints at 90 Hz and the measured jaw widths a ``source:task`` capture
records), its keypoints through a retargeter (:class:`services.retarget.offline.SkrTrack`,
warm-started frame by frame as the retarget service solves): ``skr`` (SKR with
``tcp_world_height``: the TCPs keep the world height the objects are at),
``skr_pelvis_height`` (SKR's default floor shift, which lowers the TCPs with the pelvis)
or ``gmr`` (the GMR-style baseline: isotropic scaling), then TWIST2 (the controller
core) on the simulated G1 with grippers in the same task instance
(``SimConfig(task=, task_seed=)``), in lockstep; the recorded widths are the gripper
commands, due at their recorded times. After the demonstration
and ``--tail-s`` the task's predicate decides success.

Failure causes, first that applies: ``fall`` (the controller's fall fault), ``out of
reach`` (no fingertip midpoint came within 5 cm of an object the demonstrator moved),
``missed grasp`` (reached, but the object never rose 3 cm), ``missed release`` (throw: the
ball was carried but did not land in the target), ``dropped object`` (carried, not put
where the predicate wants it).

    .venv/bin/python -m benchmarks.task_replay [--seeds 20] [--tasks pick_place deliver]

Last line: one JSON object, per task ``skr_success``, ``gmr_success``,
``skr_pelvis_height_success``, ``falls`` (all replays), ``n``, and the failure causes per
retargeter.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402

RATE_HZ = 90.0  # the capture rate of the keypoints and widths
REACH_M = 0.05
LIFT_M = 0.03


@dataclass
class Demonstration:
    """What a capture of one demonstration records, and what the demonstrator moved."""

    frames: list
    t_s: np.ndarray  # (N,) [s]
    widths_m: np.ndarray  # (N, 2) measured, left and right [m]
    moved: list[str]  # objects the demonstrator moved more than 5 cm
    success: bool


def demonstrate(task: str, seed: int) -> Demonstration:
    """The demonstration of ``task`` seed ``seed`` as a capture records it (lockstep)."""
    from common.messages import KeypointFrame
    from services.capture.task import TaskConfig, TaskDemo

    demo = TaskDemo(task, seed, TaskConfig(task=task).layout_size)
    m, d = demo.model, demo.data
    names = [o.name for o in demo.task.objects]
    start = {n: d.xpos[m.body(n).id].copy() for n in names}
    ts = np.arange(int(np.floor(demo.duration_s * RATE_HZ)) + 1) / RATE_HZ
    frames, widths = [], []
    for t in ts:
        demo.step_to(float(t))
        pose = demo.pose_at(float(t))
        frames.append(
            KeypointFrame(
                stamp_ns=int(round(t * 1e9)),
                pos_m=pose.pos_m,
                quat=pose.quat,
                valid=np.ones(len(pose.pos_m), bool),
            )
        )
        widths.append(demo.widths_m())
    demo.step_to(demo.duration_s)
    moved = [n for n in names if np.linalg.norm(d.xpos[m.body(n).id] - start[n]) > 0.05]
    return Demonstration(frames, ts, np.array(widths), moved, demo.success())


def replay(task: str, seed: int, demo: Demonstration, track, tail_s: float) -> dict:
    """One open-loop replay of ``track`` (an SkrTrack) on the G1 in the task instance."""
    import mujoco

    from services.controller import ControllerConfig
    from services.controller.loop import LOCKSTEP_T0_NS, run_lockstep
    from services.robot.mujoco_sim import MujocoSimRobot
    from world.g1_sim import SimConfig
    from world.gripper import Gripper
    from world.tasks import make_task

    cfg = ControllerConfig()
    with MujocoSimRobot(SimConfig(task=task, task_seed=seed)) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None  # connected
        grippers = [Gripper(m, s) for s in ("left", "right")]
        bodies = {n: m.body(n).id for n in demo.moved}
        z0 = {n: float(d.xpos[b][2]) for n, b in bodies.items()}
        reach = dict.fromkeys(bodies, np.inf)
        rise = dict.fromkeys(bodies, 0.0)

        def on_tick(k: int, cmd, info) -> None:
            t = (k + 1) * cfg.dt_s  # the widths due at the next tick
            i = min(int(np.searchsorted(demo.t_s, t)), len(demo.t_s) - 1)
            robot.command_grippers(demo.widths_m[i])
            for n, b in bodies.items():
                tips = [g.fingertip_midpoint_m(d) for g in grippers]
                reach[n] = min(reach[n], *(float(np.linalg.norm(p - d.xpos[b])) for p in tips))
                rise[n] = max(rise[n], float(d.xpos[b][2]) - z0[n])

        r = run_lockstep(
            robot,
            lambda t: track.reference_at(
                min(t, track.duration_s), stamp_ns=LOCKSTEP_T0_NS + int(t * 1e9)
            ),
            track.duration_s + tail_s,
            cfg,
            on_tick=on_tick,
        )
        mujoco.mj_forward(m, d)
        ok = make_task(task).success(m, d)
    if ok:
        cause = ""
    elif r.fell:
        cause = "fall"
    elif any(v > REACH_M for v in reach.values()):
        cause = "out of reach"
    elif any(v < LIFT_M for v in rise.values()):
        cause = "missed grasp"
    elif task == "throw":
        cause = "missed release"
    else:
        cause = "dropped object"
    return {
        "success": bool(ok),
        "fell": bool(r.fell),
        "cause": cause,
        "reach_m": {n: round(v, 3) for n, v in reach.items()},
        "rise_m": {n: round(v, 3) for n, v in rise.items()},
        "retarget_ok": float(np.mean(track.ok)),
    }


def measure(task: str, seeds: int, tail_s: float) -> dict:
    from services.retarget.gmr import GmrConfig, GmrRetargeter
    from services.retarget.offline import SkrTrack
    from services.retarget.skr import SkrConfig, SkrRetargeter

    runs: dict[str, list[dict]] = {"skr": [], "skr_pelvis_height": [], "gmr": []}
    for seed in range(seeds):
        demo = demonstrate(task, seed)
        k = len(demo.frames[0].pos_m)
        for name in runs:
            if name == "gmr":
                retargeter = GmrRetargeter(GmrConfig(num_keypoints=k))
            else:
                world = name == "skr"
                retargeter = SkrRetargeter(SkrConfig(num_keypoints=k, tcp_world_height=world))
            track = SkrTrack(demo.frames, retargeter=retargeter)
            res = replay(task, seed, demo, track, tail_s)
            res["seed"], res["demo_success"] = seed, demo.success
            runs[name].append(res)
            print(f"  {task} seed {seed} {name}: {json.dumps(res)}", flush=True)
    out: dict = {"n": seeds}
    for name, rs in runs.items():
        out[f"{name}_success"] = sum(r["success"] for r in rs) / seeds
        out[f"{name}_causes"] = dict(collections.Counter(r["cause"] for r in rs if r["cause"]))
    out["falls"] = sum(r["fell"] for rs in runs.values() for r in rs)
    return out


def main() -> None:
    from world.tasks import available_tasks

    ap = argparse.ArgumentParser(description="task replays through SKR and GMR (issue #13)")
    ap.add_argument("--seeds", type=int, default=20, help="demonstrations per task (seeds 0…N-1)")
    ap.add_argument("--tasks", nargs="+", default=list(available_tasks()))
    ap.add_argument("--tail-s", type=float, default=2.0, help="sim time after the demo [s]")
    a = ap.parse_args()
    out = {}
    for task in a.tasks:
        out[task] = r = measure(task, a.seeds, a.tail_s)
        print(
            f"{task:12s} SKR {r['skr_success']:.0%} {r['skr_causes']}, SKR (pelvis height) "
            f"{r['skr_pelvis_height_success']:.0%} {r['skr_pelvis_height_causes']}, GMR "
            f"{r['gmr_success']:.0%} {r['gmr_causes']}, falls {r['falls']} of {3 * a.seeds}",
            flush=True,
        )
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[0]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
