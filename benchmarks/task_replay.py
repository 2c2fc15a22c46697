"""The bridge measured on the tasks: demonstrations replayed open loop on the G1 with grippers
(the paper's SKR-vs-GMR ablation at the bridge).

For each task and seed: the robot-free demonstration (:class:`services.capture.task.TaskDemo`,
lockstep: the keypoints at 90 Hz and the measured jaw widths a ``source:task`` capture
records), its keypoints through a retargeter (:class:`services.retarget.offline.SkrTrack`,
warm-started frame by frame as the retarget service solves), then TWIST2 (the controller
core) on the simulated G1 with grippers in the same task instance
(``SimConfig(task=, task_seed=)``), in lockstep. Retargeters (``--variants``):

- ``skr``: SKR with λ_leg calibrated to the operator
  (:func:`~services.retarget.skr.calibrated_leg_scale`) and ``tcp_world_height`` (the TCPs
  keep the world height the objects are at);
- ``gmr``: the GMR-style baseline (isotropic scaling) with the same calibrated factor;
- ``skr_paper``: SKR as the paper sets it (λ_leg 0.75, the floor shift lowers the TCPs
  with the pelvis);
- ``skr_hold``: ``skr`` with the controller's drift correction held on while the
  reference stands (``DriftConfig(gate_floor=1, kp_pos=2, kp_yaw=2)``);
- ``skr_arm``: ``skr_hold`` with the controller's arm task-space correction on
  (:mod:`tracking.arm_correction`: the arm joints solved on the measured robot so that its
  TCPs meet the reference's in the world), which needs the held drift correction: without
  it the robot turns away under the corrected arms.

The robot holds the first reference for ``LEAD_IN_S`` (the controller's start blend), then
the stream plays; the gripper commands are the recorded widths at their recorded times,
``SQUEEZE_M`` narrower while the recorded jaw was held on an object
(:func:`gripper_commands`). After the demonstration and ``--tail-s`` the task's predicate
decides success.

Failure causes, first that applies: ``fall`` (the controller's fall fault), ``out of
reach`` (no fingertip midpoint came within 5 cm of an object the demonstrator moved),
``missed grasp`` (reached, but the object never rose 3 cm), ``missed release`` (throw: the
ball was carried but did not land in the target), ``dropped object`` (carried, not put
where the predicate wants it).

Where a reach falls short, each replay tells the reference from its tracking: at the tick
where the reference's fingertip midpoint (the reference pose's forward kinematics on the
robot model, grippers included) comes nearest each moved object, ``ref_reach_m`` is that
distance, ``tcp_error_m`` the robot's fingertip midpoint's distance from the reference's,
``base_error_m`` and ``base_yaw_error_deg`` the robot pelvis' horizontal position and yaw
error against the reference root's. The JSON carries their medians per variant.

    .venv/bin/python -m benchmarks.task_replay [--seeds 20] [--first-seed 0]
        [--tasks pick_place deliver] [--variants skr gmr skr_paper skr_hold skr_arm]

Last line: one JSON object, per task ``<variant>_success`` (``skr_success``,
``gmr_success``), ``falls`` (all replays), ``n``, the failure causes per variant, and
``skr_arm_arm_us``, the arm correction's mean solve time per tick [µs].
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402

RATE_HZ = 90.0  # the capture rate of the keypoints and widths
REACH_M = 0.05
LIFT_M = 0.03
LEAD_IN_S = 3.0  # the first reference held before the stream plays (the start blend is 2 s)
VARIANTS = ("skr", "gmr", "skr_paper", "skr_hold", "skr_arm")
SQUEEZE_M = 0.02  # a jaw held on an object is commanded this much narrower [m]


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
    from services.capture.task import TaskConfig, TaskDemo

    demo = TaskDemo(task, seed, TaskConfig(task=task).layout_size)
    m, d = demo.model, demo.data
    names = [o.name for o in demo.task.objects]
    start = {n: d.xpos[m.body(n).id].copy() for n in names}
    ts = np.arange(int(np.floor(demo.duration_s * RATE_HZ)) + 1) / RATE_HZ
    frames, widths = [], []
    for t in ts:
        demo.step_to(float(t))
        frames.append(demo.pose_at(float(t)).keypoint_frame(int(round(t * 1e9))))
        widths.append(demo.widths_m())
    demo.step_to(demo.duration_s)
    moved = [n for n in names if np.linalg.norm(d.xpos[m.body(n).id] - start[n]) > 0.05]
    return Demonstration(frames, ts, np.array(widths), moved, demo.success())


def gripper_commands(widths_m: np.ndarray) -> np.ndarray:
    """The gripper commands (N, 2) [m] of recorded jaw widths: where the recorded jaw was
    held short of fully open (on an object) it is commanded ``SQUEEZE_M`` narrower, so that
    the position servo squeezes with its force limit instead of only touching."""
    from services.capture.demonstrator import GRIP_OPEN_M

    held = widths_m < GRIP_OPEN_M - 0.005
    return np.where(held, np.maximum(widths_m - SQUEEZE_M, 0.0), widths_m)


def controller_config(variant: str):
    """The controller's configuration for ``variant`` (the default but for ``skr_hold`` and
    ``skr_arm``)."""
    from services.controller import ControllerConfig, DriftConfig
    from tracking.arm_correction import ArmCorrectionConfig

    if variant not in ("skr_hold", "skr_arm"):
        return ControllerConfig()
    return ControllerConfig(
        drift=DriftConfig(gate_floor=1.0, kp_pos=2.0, kp_yaw=2.0),
        arm=ArmCorrectionConfig(enabled=variant == "skr_arm"),
    )


def replay(task: str, seed: int, demo: Demonstration, track, tail_s: float, cfg=None) -> dict:
    """One open-loop replay of ``track`` (an SkrTrack) on the G1 in the task instance, through
    the controller configured by ``cfg`` (a ControllerConfig; default: the default)."""
    import mujoco

    from common.g1 import JOINT_NAMES
    from services.controller import ControllerConfig
    from services.controller.loop import LOCKSTEP_T0_NS, run_lockstep
    from services.robot.mujoco_sim import MujocoSimRobot
    from tracking.reference import rpy_from_quat, wrap_angle
    from world.g1_sim import SimConfig
    from world.gripper import Gripper
    from world.tasks import make_task

    cfg = cfg or ControllerConfig()
    arm_s: list[float] = []
    with MujocoSimRobot(SimConfig(task=task, task_seed=seed)) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None  # connected
        grippers = [Gripper(m, s) for s in ("left", "right")]
        bodies = {n: m.body(n).id for n in demo.moved}
        z0 = {n: float(d.xpos[b][2]) for n, b in bodies.items()}
        reach = dict.fromkeys(bodies, np.inf)
        rise = dict.fromkeys(bodies, 0.0)
        # The reference pose on a scratch copy of the robot (forward kinematics only).
        d_ref = mujoco.MjData(m)
        root = int(m.jnt_qposadr[m.joint("floating_base_joint").id])
        qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        pelvis = m.body("pelvis").id
        nearest = {n: {"ref_reach_m": np.inf} for n in bodies}

        commands = gripper_commands(demo.widths_m)

        def on_tick(k: int, cmd, info) -> None:
            if info.arm_s > 0:
                arm_s.append(info.arm_s)
            t = (k + 1) * cfg.dt_s - LEAD_IN_S  # the widths due at the next tick
            i = min(int(np.searchsorted(demo.t_s, max(t, 0.0))), len(demo.t_s) - 1)
            robot.command_grippers(commands[i])
            q = track.q_at(float(np.clip(k * cfg.dt_s - LEAD_IN_S, 0.0, track.duration_s)))
            d_ref.qpos[root : root + 7] = q[:7]
            d_ref.qpos[qadr] = q[7:]
            mujoco.mj_kinematics(m, d_ref)
            tips = [g.fingertip_midpoint_m(d) for g in grippers]
            ref_tips = [g.fingertip_midpoint_m(d_ref) for g in grippers]
            for n, b in bodies.items():
                reach[n] = min(reach[n], *(float(np.linalg.norm(p - d.xpos[b])) for p in tips))
                rise[n] = max(rise[n], float(d.xpos[b][2]) - z0[n])
                gap = [float(np.linalg.norm(p - d.xpos[b])) for p in ref_tips]
                j = int(np.argmin(gap))
                if gap[j] < nearest[n]["ref_reach_m"]:
                    yaw = rpy_from_quat(d.qpos[root + 3 : root + 7])[2] - rpy_from_quat(q[3:7])[2]
                    nearest[n] = {
                        "ref_reach_m": gap[j],
                        "tcp_error_m": float(np.linalg.norm(tips[j] - ref_tips[j])),
                        "base_error_m": float(np.linalg.norm(d.xpos[pelvis][:2] - q[:2])),
                        "base_yaw_error_deg": float(np.degrees(abs(wrap_angle(yaw)))),
                    }

        r = run_lockstep(
            robot,
            lambda t: track.reference_at(
                float(np.clip(t - LEAD_IN_S, 0.0, track.duration_s)),
                stamp_ns=LOCKSTEP_T0_NS + int(t * 1e9),
            ),
            LEAD_IN_S + track.duration_s + tail_s,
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
        "arm_us": round(float(np.mean(arm_s)) * 1e6, 1) if arm_s else 0.0,
        "nearest": {n: {k: round(v, 3) for k, v in e.items()} for n, e in nearest.items()},
    }


def measure(task: str, seeds: int, tail_s: float, variants: list[str], first_seed: int = 0) -> dict:
    from services.retarget.gmr import GmrConfig, GmrRetargeter
    from services.retarget.offline import SkrTrack
    from services.retarget.skr import SkrConfig, SkrRetargeter, calibrated_leg_scale

    runs: dict[str, list[dict]] = {v: [] for v in variants}
    t_start = time.monotonic()
    for j, seed in enumerate(range(first_seed, first_seed + seeds)):
        demo = demonstrate(task, seed)
        k = len(demo.frames[0].pos_m)
        leg = calibrated_leg_scale(demo.frames[0])
        for name in runs:
            if name == "gmr":
                retargeter = GmrRetargeter(GmrConfig(num_keypoints=k, leg_scale=leg))
            elif name in ("skr", "skr_hold", "skr_arm"):
                retargeter = SkrRetargeter(
                    SkrConfig(num_keypoints=k, leg_scale=leg, tcp_world_height=True)
                )
            else:  # skr_paper: the paper's λ_leg and floor shift
                retargeter = SkrRetargeter(SkrConfig(num_keypoints=k))
            track = SkrTrack(demo.frames, retargeter=retargeter)
            res = replay(task, seed, demo, track, tail_s, controller_config(name))
            res["seed"], res["demo_success"] = seed, demo.success
            runs[name].append(res)
            print(f"  {task} seed {seed} {name}: {json.dumps(res)}", flush=True)
        done = j + 1
        eta = (time.monotonic() - t_start) / done * (seeds - done)
        print(f"  {task}: {done}/{seeds} seeds, ETA {eta:.0f} s", flush=True)
    out: dict = {"n": seeds}
    for name, rs in runs.items():
        out[f"{name}_success"] = sum(r["success"] for r in rs) / seeds
        out[f"{name}_causes"] = dict(collections.Counter(r["cause"] for r in rs if r["cause"]))
        near = [e for r in rs for e in r["nearest"].values()]
        out[f"{name}_nearest_median"] = (
            {k: round(float(np.median([e[k] for e in near])), 3) for k in near[0]} if near else {}
        )
        if any(r["arm_us"] for r in rs):  # the arm correction's solve per tick [µs]
            out[f"{name}_arm_us"] = round(float(np.mean([r["arm_us"] for r in rs])), 1)
    out["falls"] = sum(r["fell"] for rs in runs.values() for r in rs)
    return out


def main() -> None:
    from benchmarks.task_demos import per_task

    ap = argparse.ArgumentParser(description="task replays through SKR and GMR")
    ap.add_argument("--seeds", type=int, default=20, help="demonstrations per task")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first … first + N - 1")
    ap.add_argument("--tail-s", type=float, default=2.0, help="sim time after the demo [s]")
    ap.add_argument("--variants", nargs="+", default=["skr", "gmr"], choices=VARIANTS)
    per_task(
        ap,
        lambda task, a: measure(task, a.seeds, a.tail_s, a.variants, a.first_seed),
        lambda task, r, a: (
            f"{task:12s} "
            + ", ".join(f"{v} {r[f'{v}_success']:.0%} {r[f'{v}_causes']}" for v in a.variants)
            + f", falls {r['falls']} of {len(a.variants) * a.seeds}"
        ),
    )


if __name__ == "__main__":
    main()
