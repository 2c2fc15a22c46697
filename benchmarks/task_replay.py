"""The bridge measured on the tasks: demonstrations replayed open loop on the G1 with grippers
(the paper's SKR-vs-GMR ablation at the bridge).

For each task and seed: the robot-free demonstration (:class:`services.capture.task.TaskDemo`,
lockstep: the keypoints at 90 Hz and the measured jaw widths a ``source:task`` capture
records), its keypoints through a retargeter (:class:`services.retarget.offline.SkrTrack`,
warm-started frame by frame as the retarget service solves), then TWIST2 (the controller
core) on the simulated G1 with grippers in the same task instance
(``SimConfig(task=, task_seed=)``), in lockstep. The bridge's settings (``--variants``:
``skr``, ``gmr``, ``skr_paper``, ``skr_hold``, ``skr_arm``, ``gmr_arm``) are
:mod:`deploy.bridge`'s.

The robot, spawned in its default pose with its feet on the first reference's
(:func:`stance_spawn`), holds the first reference for ``LEAD_IN_S`` (the controller's start
blend), then the stream plays; the gripper commands are the recorded widths at their recorded times,
squeezed as the retarget service squeezes them (:mod:`deploy.bridge`). After the
demonstration and ``--tail-s`` the task's predicate decides success.

``--realtime``: each replay runs live instead, through the real processes on a real Zenoh
bus in real time (:func:`realtime_replay`): the ``sim`` profile under supervisord in the
task instance (:func:`deploy.demo.demo_profile`: router, robot bridge with the MuJoCo G1
in the task world, controller and retarget with the variant's arguments, status), and the
demonstrator as a ``source:task`` capture in this process (no wrist images, no recorder),
standing ``LEAD_IN_S`` in its first pose before the script plays. The stack is started
per replay. The predicate is judged on the robot's world from the robot's states
(:class:`deploy.demo.Phase`) ``REALTIME_TAIL_S`` after the demonstration, within the
controller's 2 s hold of its last reference (the lockstep replays keep streaming the
last reference through ``--tail-s``); reach and rise come from the robot's states (every
~20 ms), falls from the controller's fall fault count. Where it differs from lockstep: the
robot spawns at the origin in its default pose (lockstep: on the first reference's feet), the
retarget service places the demonstration at the robot's measured pelvis (lockstep: the
nominal standing pose at the origin), gates the keypoint frames (stamps, speeds), and the
streams cross the bus with their latencies and the host's scheduling. Each live replay's
line also holds ``errors``, each service's error counts during it (the controller's
``reference_stale`` counts the tail's ticks: no reference comes after the demonstration),
and ``start_pelvis``, the robot's pelvis x, y [m] and heading [deg] where the retarget
service placed the demonstration; one whose stack failed (did not come up, the robot's
states stopped) counts as ``live run failed`` and the replays go on.

Failure causes, first that applies: ``fall`` (the controller's fall fault), ``out of
reach`` (no fingertip midpoint came within 5 cm of an object the demonstrator moved),
``missed grasp`` (reached, but the object never rose 3 cm), ``missed release`` (throw: the
ball was carried but did not land in the target), ``dropped object`` (carried, not put
where the predicate wants it).

Where a reach falls short, each lockstep replay tells the reference from its tracking: at the tick
where the reference's fingertip midpoint (the reference pose's forward kinematics on the
robot model, grippers included) comes nearest each moved object, ``ref_reach_m`` is that
distance, ``tcp_error_m`` the robot's fingertip midpoint's distance from the reference's,
``base_error_m`` and ``base_yaw_error_deg`` the robot pelvis' horizontal position and yaw
error against the reference root's. The JSON carries their medians per variant (lockstep).

    .venv/bin/python -m benchmarks.task_replay [--seeds 20] [--first-seed 0]
        [--tasks pick_place deliver] [--variants skr gmr skr_paper skr_hold skr_arm gmr_arm]
        [--realtime [--run-dir run/task_replay]]

Last line: one JSON object, per task ``<variant>_success`` (``skr_success``,
``gmr_success``; ``realtime_<variant>_success`` with ``--realtime``), ``falls`` (all
replays), ``n``, the failure causes per variant, and ``skr_arm_arm_us``, the arm
correction's mean solve time per tick [µs] (lockstep).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402

from deploy.bridge import (  # noqa: E402
    LEAD_IN_S,
    VARIANTS,
    controller_args,
    controller_config,
    retarget_args,
    retarget_config,
)

if TYPE_CHECKING:
    from common.bus import Bus, BusConfig, Subscriber

RATE_HZ = 90.0  # the capture rate of the keypoints and widths
REACH_M = 0.05
LIFT_M = 0.03
LOCKSTEP_TAIL_S = 2.0  # the predicate this long after the demonstration [s], lockstep
REALTIME_TAIL_S = 1.0  # and live
_COUNTED = ("controller", "retarget", "robot")  # live: the services whose errors are reported
LIVE_FAILED = "live run failed"  # the cause of a live run whose stack failed


@dataclass
class Demonstration:
    """What a capture of one demonstration records, and what the demonstrator moved."""

    frames: list
    duration_s: float  # the script's [s]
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
    return Demonstration(frames, demo.duration_s, ts, np.array(widths), moved, demo.success())


class Reach:
    """How near the robot's fingertip midpoints came to each object the demonstrator moved
    (``reach``, [m]) and how far each object rose above its height in the first pose
    (``rise``, [m]), over the poses :meth:`update` is given.

    Args:
        m, d: The robot's world and its first pose (after kinematics).
        moved: The objects the demonstrator moved.
    """

    def __init__(self, m, d, moved: list[str]):
        from world.gripper import Gripper

        self.grippers = [Gripper(m, s) for s in ("left", "right")]
        self.bodies = {n: m.body(n).id for n in moved}
        self.z0 = {n: float(d.xpos[b][2]) for n, b in self.bodies.items()}
        self.reach = dict.fromkeys(self.bodies, np.inf)
        self.rise = dict.fromkeys(self.bodies, 0.0)

    def update(self, d) -> list[np.ndarray]:
        """Take the pose in ``d`` (after kinematics); the fingertip midpoints (left, right) [m]."""
        tips = [g.fingertip_midpoint_m(d) for g in self.grippers]
        for n, b in self.bodies.items():
            self.reach[n] = min(
                self.reach[n], *(float(np.linalg.norm(p - d.xpos[b])) for p in tips)
            )
            self.rise[n] = max(self.rise[n], float(d.xpos[b][2]) - self.z0[n])
        return tips

    def cause(self, task: str, success: bool, fell: bool) -> str:
        """The failure cause (module docstring); "" on success."""
        if success:
            return ""
        if fell:
            return "fall"
        if any(v > REACH_M for v in self.reach.values()):
            return "out of reach"
        if any(v < LIFT_M for v in self.rise.values()):
            return "missed grasp"
        return "missed release" if task == "throw" else "dropped object"

    def figures(self) -> dict:
        return {
            "reach_m": {n: round(v, 3) for n, v in self.reach.items()},
            "rise_m": {n: round(v, 3) for n, v in self.rise.items()},
        }


class RobotPose:
    """Where the G1's configuration sits in a model's qpos: ``root`` (the floating base's 7,
    position then wxyz quaternion) and ``joints`` (the 29 joints, SDK order).

    Args:
        m: The robot's world (a compiled model).
    """

    def __init__(self, m):
        from common.g1 import JOINT_NAMES

        self.root = int(m.jnt_qposadr[m.joint("floating_base_joint").id])
        self.joints = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])

    def set(self, d, q: np.ndarray) -> None:
        """Pose the robot in ``d`` at the 36-D configuration ``q`` (root pose, 29 joints);
        the rest of the scene as it is, no kinematics run."""
        d.qpos[self.root : self.root + 7] = q[:7]
        d.qpos[self.joints] = q[7:]


def stance_spawn(q_ref: np.ndarray) -> tuple[float, float, float]:
    """The base x, y [m] and yaw [rad] at which the G1, spawned in its default pose, has its
    feet where the reference ``q_ref`` (36-D) has them: the midpoint of its two foot
    keypoints on the reference's, heading the reference's. The G1's default pose stands
    its feet 4.7 cm ahead of its pelvis and the operator's standing reference over it;
    spawned at the reference's root, it stands up that far ahead of its reference."""
    from common.g1 import DEFAULT_JOINT_POS, Keypoint
    from common.kinematics import G1Kinematics
    from tracking.reference import rpy_from_quat

    feet = (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT)
    kin = G1Kinematics()
    yaw = float(rpy_from_quat(q_ref[3:7])[2])
    at_origin = kin.keypoint_poses(
        kin.configuration(
            DEFAULT_JOINT_POS, (0.0, 0.0, 0.8), (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        ),
        feet,
    )[:, :2, 3].mean(axis=0)
    wanted = kin.keypoint_poses(q_ref, feet)[:, :2, 3].mean(axis=0)
    x, y = wanted - at_origin
    return float(x), float(y), yaw


def replay(task: str, seed: int, demo: Demonstration, variant: str, tail_s: float) -> dict:
    """One open-loop replay of ``demo`` in lockstep: its keypoints through ``variant``'s
    retargeter (:class:`~services.retarget.offline.SkrTrack`), its widths as the retarget
    service commands them, TWIST2 configured as ``variant``'s controller, on the G1 in the
    task instance."""
    import mujoco

    from services.controller.loop import LOCKSTEP_T0_NS, run_lockstep
    from services.retarget.base import make_retargeter
    from services.retarget.offline import SkrTrack
    from services.retarget.service import squeezed_widths
    from services.robot.mujoco_sim import MujocoSimRobot
    from tracking.reference import rpy_from_quat, wrap_angle
    from world.g1_sim import SimConfig
    from world.tasks import make_task

    rc, cfg = retarget_config(variant, demo.frames[0]), controller_config(variant)
    track = SkrTrack(demo.frames, retargeter=make_retargeter(rc.retargeter))
    commands = squeezed_widths(demo.widths_m, rc.grip_held_below_m, rc.grip_squeeze_m)
    arm_s: list[float] = []
    spawn = stance_spawn(track.q[0])
    with MujocoSimRobot(SimConfig(task=task, task_seed=seed, init_base_xy_yaw=spawn)) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None  # connected
        reach = Reach(m, d, demo.moved)
        # The reference pose on a scratch copy of the robot (forward kinematics only).
        d_ref = mujoco.MjData(m)
        pose = RobotPose(m)
        pelvis = m.body("pelvis").id
        nearest = {n: {"ref_reach_m": np.inf} for n in reach.bodies}

        def on_tick(k: int, cmd, info) -> None:
            if info.arm_s > 0:
                arm_s.append(info.arm_s)
            t = (k + 1) * cfg.dt_s - LEAD_IN_S  # the widths due at the next tick
            i = min(int(np.searchsorted(demo.t_s, max(t, 0.0))), len(demo.t_s) - 1)
            robot.command_grippers(commands[i])
            q = track.q_at(float(np.clip(k * cfg.dt_s - LEAD_IN_S, 0.0, track.duration_s)))
            pose.set(d_ref, q)
            mujoco.mj_kinematics(m, d_ref)
            tips = reach.update(d)
            ref_tips = [g.fingertip_midpoint_m(d_ref) for g in reach.grippers]
            for n, b in reach.bodies.items():
                gap = [float(np.linalg.norm(p - d.xpos[b])) for p in ref_tips]
                j = int(np.argmin(gap))
                if gap[j] < nearest[n]["ref_reach_m"]:
                    yaw = (
                        rpy_from_quat(d.qpos[pose.root + 3 : pose.root + 7])[2]
                        - rpy_from_quat(q[3:7])[2]
                    )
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
    return {
        "success": bool(ok),
        "fell": bool(r.fell),
        "cause": reach.cause(task, ok, r.fell),
        **reach.figures(),
        "retarget_ok": float(np.mean(track.ok)),
        "arm_us": round(float(np.mean(arm_s)) * 1e6, 1) if arm_s else 0.0,
        "nearest": {n: {k: round(v, 3) for k, v in e.items()} for n, e in nearest.items()},
    }


def _pelvis_pose(state) -> list[float]:
    """A robot state's pelvis x, y [m] and heading [deg] (where the live retarget places
    the demonstration; lockstep: 0, 0, 0)."""
    from tracking.reference import rpy_from_quat

    if state.base_pos_m is None or state.base_quat is None:
        return []
    yaw = float(np.degrees(rpy_from_quat(state.base_quat)[2]))
    return [
        round(float(state.base_pos_m[0]), 3),
        round(float(state.base_pos_m[1]), 3),
        round(yaw, 1),
    ]


@dataclass
class LiveStack:
    """A stack up under supervisord (:func:`live_stack`): a bus session on its router, the
    robot's states on it, that bus's config and the status service's URL."""

    bus: Bus
    states: Subscriber
    bus_cfg: BusConfig
    url: str


@contextlib.contextmanager
def live_stack(profile, run_dir: str, session: str, up_timeout_s: float = 120.0):
    """``profile`` under supervisord in ``run_dir`` on free loopback ports, yielded as a
    :class:`LiveStack` (bus session ``session``) once every program is up and a robot state
    came; the session closed and the stack stopped on the way out.

    Raises:
        BifrostError: the stack did not come up within ``up_timeout_s`` [s], or no robot
            state came within 5 s of it.
    """
    from benchmarks.harness import free_port
    from bifrost_cli import down, up
    from bifrost_cli.cli import bus_from_run_dir
    from common.bus import Bus, BusConfig
    from common.errors import BifrostError
    from common.topics import ROBOT_STATE
    from deploy.demo import wait_up

    router = f"tcp/127.0.0.1:{free_port()}"
    overrides = {"LISTEN": router, "CONNECT": router, "STATUS_PORT": str(free_port())}
    run = up(profile, run_dir, overrides=overrides)
    try:
        url = run.status_url()
        wait_up(url, up_timeout_s, run_dir, profile.programs)
        bus_cfg = bus_from_run_dir(BusConfig(), run_dir)
        with Bus(bus_cfg, session) as bus:
            states = bus.subscriber(ROBOT_STATE, newest_only=True)
            if not states.wait(5.0):
                raise BifrostError("no robot state within 5 s of the services being up")
            yield LiveStack(bus, states, bus_cfg, url)
    finally:
        down(run_dir)


def service_errors(url: str) -> dict[str, dict[str, int]]:
    """The error counts of the live services that the figures report (``_COUNTED``), from
    the status service at ``url``."""
    from bifrost_cli import fetch_json

    return {n: fetch_json(url, f"/services/{n}")["errors"] for n in _COUNTED}


def errors_since(before: dict, after: dict) -> dict[str, dict[str, int]]:
    """Per service, the error counts that grew from ``before`` to ``after``
    (:func:`service_errors`), by how much."""
    return {
        n: {k: v - before[n].get(k, 0) for k, v in after[n].items() if v > before[n].get(k, 0)}
        for n in after
    }


def realtime_profile(task: str, seed: int, demo: Demonstration, variant: str):
    """The supervisor profile of a live replay: the ``sim`` profile in the task instance
    (:func:`deploy.demo.demo_profile`) without capture, recorder and viewer, the retarget
    service and the controller with ``variant``'s arguments."""
    from deploy.demo import demo_profile

    return demo_profile(
        task,
        seed,
        without=("capture", "recorder", "viewer"),
        args={
            "retarget": retarget_args(variant, demo.frames[0]),
            "controller": controller_args(variant),
        },
    )


def realtime_replay(
    task: str,
    seed: int,
    demo: Demonstration,
    variant: str,
    run_dir: str,
    tail_s: float = REALTIME_TAIL_S,
    up_timeout_s: float = 120.0,
) -> dict:
    """One replay of ``demo`` live (module docstring): the stack started in ``run_dir`` on
    free loopback ports, the demonstrator run in this process, the predicate judged
    ``tail_s`` [s] after it, the stack stopped.

    Raises:
        BifrostError: the stack did not come up, or no robot state came.
        StaleError: the robot's states stopped for a second.
    """
    import threading

    from deploy.demo import Phase, in_thread, run_demonstrator
    from services.capture.task import TaskConfig
    from world.g1_sim import SimConfig, SimScene

    t0 = time.monotonic()
    profile = realtime_profile(task, seed, demo, variant)
    scene = SimScene(SimConfig(task=task, task_seed=seed))  # the robot's world
    source = TaskConfig(task=task, seed=seed, cameras=False, record=False, lead_in_s=LEAD_IN_S)
    stop = threading.Event()
    with live_stack(profile, run_dir, "task_replay", up_timeout_s) as live:
        try:
            phase = Phase(live.states, scene, task)
            before = service_errors(live.url)
            scene.set_state(phase.start)
            start_pelvis = _pelvis_pose(phase.start)
            reach = Reach(scene.model, scene.data, demo.moved)
            lowest = float("inf")
            thread, out = in_thread(
                run_demonstrator, source, live.bus_cfg, stop, LEAD_IN_S + demo.duration_s + 0.1
            )
            t_end = None
            while t_end is None or time.monotonic() < t_end:
                state = live.states.latest(1.0)
                scene.set_state(state)
                reach.update(scene.data)
                if state.base_pos_m is not None:
                    lowest = min(lowest, float(state.base_pos_m[2]))
                if t_end is None and not thread.is_alive():
                    if "error" in out:
                        raise out["error"]
                    t_end = time.monotonic() + tail_s
                time.sleep(0.02)
            judged = phase.judge()
            errors = errors_since(before, service_errors(live.url))
        finally:
            stop.set()
    wall_s = time.monotonic() - t0
    fell = errors["controller"].get("fall", 0) > 0
    return {
        "success": bool(judged["success"]),
        "fell": bool(fell),
        "cause": reach.cause(task, judged["success"], fell),
        **reach.figures(),
        "start_pelvis": start_pelvis,
        "lowest_pelvis_m": round(lowest, 3),
        "moved_m": {n: round(v, 3) for n, v in judged["moved_m"].items()},
        "errors": errors,
        "wall_s": round(wall_s, 1),
        "load": round(os.getloadavg()[0], 2),
    }


def measure(
    task: str,
    seeds: int,
    tail_s: float | None,
    variants: list[str],
    first_seed: int = 0,
    run_dir: str | None = None,
) -> dict:
    """The replays of seeds ``first_seed`` … ``first_seed + seeds - 1`` per variant, in
    lockstep, or live with ``run_dir`` (:func:`realtime_replay`); their figures by variant
    (``realtime_<variant>`` live). ``tail_s`` None: the mode's default."""
    from common.errors import BifrostError

    prefix = "" if run_dir is None else "realtime_"
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    t_start = time.monotonic()
    if tail_s is None:
        tail_s = LOCKSTEP_TAIL_S if run_dir is None else REALTIME_TAIL_S
    for j, seed in enumerate(range(first_seed, first_seed + seeds)):
        demo = demonstrate(task, seed)
        for name in runs:
            if run_dir is None:
                res = replay(task, seed, demo, name, tail_s)
            else:
                try:
                    res = realtime_replay(task, seed, demo, name, run_dir, tail_s)
                except BifrostError as err:  # a stack that failed: counted, the rest goes on
                    res = {"success": False, "fell": False, "cause": LIVE_FAILED}
                    res["error"] = f"{type(err).__name__}: {err}"
            res["seed"], res["demo_success"] = seed, demo.success
            runs[name].append(res)
            print(f"  {task} seed {seed} {prefix}{name}: {json.dumps(res)}", flush=True)
        done = j + 1
        eta = (time.monotonic() - t_start) / done * (seeds - done)
        print(f"  {task}: {done}/{seeds} seeds, ETA {eta:.0f} s", flush=True)
    out: dict = {"n": seeds}
    for name, rs in runs.items():
        key = prefix + name
        out[f"{key}_success"] = sum(r["success"] for r in rs) / seeds
        out[f"{key}_causes"] = dict(collections.Counter(r["cause"] for r in rs if r["cause"]))
        near = [e for r in rs for e in r.get("nearest", {}).values()]
        if near:
            out[f"{key}_nearest_median"] = {
                k: round(float(np.median([e[k] for e in near])), 3) for k in near[0]
            }
        if any(r.get("arm_us") for r in rs):  # the arm correction's solve per tick [µs]
            out[f"{key}_arm_us"] = round(float(np.mean([r["arm_us"] for r in rs])), 1)
    out["falls"] = sum(r["fell"] for rs in runs.values() for r in rs)
    return out


def main() -> None:
    from benchmarks.task_demos import per_task

    ap = argparse.ArgumentParser(description="task replays through SKR and GMR")
    ap.add_argument("--seeds", type=int, default=20, help="demonstrations per task")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first … first + N - 1")
    ap.add_argument(
        "--tail-s",
        type=float,
        default=None,
        help=f"time after the demo [s] (default: {LOCKSTEP_TAIL_S:g}, {REALTIME_TAIL_S:g} live)",
    )
    ap.add_argument("--variants", nargs="+", default=["skr", "gmr"], choices=VARIANTS)
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="live: the real processes on a real Zenoh bus in real time (a stack per replay)",
    )
    ap.add_argument("--run-dir", default="run/task_replay", help="--realtime: supervisord's")

    def line(task: str, r: dict, a: argparse.Namespace) -> str:
        keys = [("realtime_" if a.realtime else "") + v for v in a.variants]
        rates = ", ".join(f"{k} {r[f'{k}_success']:.0%} {r[f'{k}_causes']}" for k in keys)
        return f"{task:12s} {rates}, falls {r['falls']} of {len(keys) * a.seeds}"

    per_task(
        ap,
        lambda task, a: measure(
            task, a.seeds, a.tail_s, a.variants, a.first_seed, a.run_dir if a.realtime else None
        ),
        line,
    )


if __name__ == "__main__":
    main()
