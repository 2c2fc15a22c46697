"""Closed-loop evaluation of a trained policy on the simulated G1 in the task world.

Each trial, in lockstep (the simulator waits for the policy), on a seed ``--first-seed`` …
(seeds that no training demonstration used):

- **observation**, as the policy service takes it (:class:`services.policy.service.PolicyService`,
  in this process, the checkpoint's EMA weights): the robot's left and right wrist images,
  rendered from the grippers' fisheye wrist cameras in the robot's task world
  (:class:`world.camera.WristCamera`, the policy's image size, JPEG-encoded and decoded as
  the cameras and the service do), and the robot states' lower-body joints, the q_low
  history interpolated at the image stamp;
- **action**: the chunk decoded (eq. rel_decode) against the keypoints of the reference
  the controller tracked at the observation time (every reference pushed to the controller
  also goes to the policy service, as the bus's ``retarget/reference`` does), its steps
  solved into references by the retarget service's deployment
  path (:class:`services.retarget.service.ChunkExecutor`: anchor, bounds, hold, drop, the
  gripper squeeze), the references tracked by TWIST2 with the ``skr_arm`` controller
  settings (:func:`deploy.bridge.controller_config`: the held drift correction
  and the arm task-space correction), each step's gripper widths commanded to the G1's
  grippers at the step's time;
- **latency**: the service's clock runs on the simulator's time, advanced by the wall time
  spent from the observation (rendering, encoding, inference, decoding) to the chunk: the
  chunk takes effect that much simulated time after its observation and the steps whose
  time has passed by then are dropped, as real time on this host would give. The robot's
  action latency (``robot_action_s``) comes from ``--calibration`` (default 0).
  Simplified: images are rendered at the observation tick (the real cameras deliver the
  newest frame of a 30 Hz stream), and a chunk takes effect at the first 50 Hz control tick
  after it is ready.

The robot, spawned in its default pose with its feet on the first reference's
(:func:`benchmarks.task_replay.stance_spawn`), stands ``LEAD_IN_S`` (the controller's start
blend) on the first reference of the seed's demonstration as the bridge retargets it
(``skr_arm``'s retargeter, :func:`deploy.bridge.retarget_config`: the operator standing,
where every demonstration and every open-loop replay starts; the retarget service's warm
start), then the policy observes every ``executed_steps`` chunk steps (later when a
prediction overran). A trial ends when the task's predicate holds (checked every 0.5 s;
the time to success counts from the first observation), when the controller reports a
fall, or after ``--max-s`` (default 1.5 times the demonstrator's duration for the seed).
Failure causes as :class:`benchmarks.task_replay.Reach` gives them (``fall``, ``out of
reach``, ``missed grasp``, ``missed release``, ``dropped object``), against the objects the
demonstrator moves in the seed's instance.

Ablations, on the same seeds in the same run:

- ``gmr``: the GMR-style retargeter at deployment (``retargeter:gmr``) in place of SKR;
- ``k5``: K5 in place of K7 (a K7 task, ``under_table``): the demonstration's first five
  keypoints (:func:`with_keypoints`; K5 is K7 without the knees), retargeted and decoded in
  K5, and the policy of ``--k5-checkpoint`` (trained on the K5 export of the same
  recordings); the oracle needs none;
- ``no_latency_match``: with latencies injected into the robot (``--camera-delay-s``,
  ``--action-delay-s``: :class:`InjectedLatency`), the service does not know them; the
  baseline of the same run does (its calibration holds them). The oracle's chunks follow
  the clock, not the images, so this ablation tells only for a policy;
- ``reference_cameras`` (a diagnosis, not one of the paper's): the wrist cameras render the
  robot posed at the reference last sent (its root and joints; the jaws and the objects as
  simulated), the poses the training images were rendered at, in place of the robot's
  measured ones. What it gains on the baseline is what the controller's tracking error of
  the wrists (the cameras' poses) costs the policy. For a policy only, as above.

``--realtime``: each seed also runs live, in real time over a real Zenoh bus
(:func:`realtime_trial`, figures under ``realtime_``): the ``sim-deploy`` profile's robot
bridge, wrist cameras, retarget service and controller as processes under supervisord in
the task instance, the policy service in this process, the standing lead-in published on
the bus; the latencies are then the host's own. Its figures sit beside the lockstep
baseline's of the same seeds. A live trial whose stack failed (did not come up, the
robot's states stopped) counts as ``live run failed`` and the trials go on.

``--oracle`` (in place of ``--checkpoint``): the deployment path's upper bound. Each seed's
chunks are its demonstration's own future keypoints, encoded as the dataset encodes a row's
action in ``--oracle-action-frame`` (``keypoint``, the default, or ``pelvis``: the frame of
the policy it bounds; :class:`DemonstrationOracle`, the demonstration retargeted with the
bridge's settings), through the same observation timing, decoding, ChunkExecutor, TWIST2
and sim.

    .venv/bin/python -m benchmarks.task_eval (--checkpoint runs/p1/best.pt
        | --oracle [--oracle-action-frame pelvis])
        [--tasks pick_place] [--seeds 20] [--first-seed 0] [--ablations gmr k5]
        [--k5-checkpoint runs/p1_k5/best.pt]
        [--ablations no_latency_match --camera-delay-s 0.1 --action-delay-s 0.1]
        [--realtime [--run-dir run/task_eval]]

Last line: one JSON object, per task ``oracle`` (true: the oracle's figures), ``success``
(rate), ``n``, ``falls``, ``mean_time_to_success_s``, ``causes``, ``reach_m_median`` (per
object the median over trials of the hands' closest approach [m]),
``clamped_steps_median`` (steps whose targets the policy's keypoint box bounded),
``camera_error_median`` (the robot's wrist cameras against the cameras of the robot posed
at the reference last sent, at each observation, both sides: the median over trials of
each trial's median angle [deg] and distance [cm]; what the controller's tracking error of
the wrists makes the policy see, in the ``reference_cameras`` ablation too),
``latency_ms`` (observation to chunk, p50 and max), ``<ablation>_success`` and
``<ablation>_falls`` (and ``realtime_success``, ``realtime_falls`` with ``--realtime``);
and the load average.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402

from benchmarks.task_replay import (  # noqa: E402
    LIVE_FAILED,
    Demonstration,
    Reach,
    RobotPose,
    demonstrate,
    stance_spawn,
)
from deploy.bridge import (  # noqa: E402
    LEAD_IN_S,
    controller_args,
    controller_config,
    grip_args,
    retarget_config,
)
from services.policy.config import ACTION_FRAMES, ActionFrame  # noqa: E402

CONTROLLER_VARIANT = "skr_arm"
RETARGETERS = ("skr", "gmr")  # the deployment retargeter of the baseline, and the ablation
ABLATIONS = ("gmr", "k5", "no_latency_match", "reference_cameras")  # module docstring
SEGMENT_S = 0.5  # the predicate is checked this often [s]
JPEG_QUALITY = 90  # the simulated wrist cameras' (services.robot.cameras)
# Live trials: the standing reference's period [s] (the retarget service's 50 Hz), and the
# SCHED_FIFO priority of it and of the policy service (the retarget service's, 30).
_STAND_PERIOD_S = 0.02
_LIVE_PRIORITY = 30


def deployment_args(retargeter: str, num_keypoints: int) -> tuple[str, ...]:
    """The retarget service's arguments at deployment: the gripper squeeze of the replays
    (:func:`~deploy.bridge.grip_args`) and the retargeter for ``num_keypoints``."""
    if retargeter not in RETARGETERS:
        raise ValueError(f"unknown retargeter {retargeter!r}; valid: {', '.join(RETARGETERS)}")
    return (
        "--mode",
        "deployment",
        *grip_args(),
        f"retargeter:{retargeter}",
        "--retargeter.num-keypoints",
        str(num_keypoints),
    )


@dataclasses.dataclass(frozen=True)
class InjectedLatency:
    """Latencies a trial adds to the simulated robot's cameras and actuation [s], and
    whether the policy service knows them (latency matching, as UMI calibrates it).

    Attributes:
        camera_s: An image shows the world ``camera_s`` before it arrives.
        action_s: A reference or gripper command takes effect ``action_s`` after it is sent.
        matched: The service's calibration holds both: the image stamps are the photon
            time (the bus contract: the camera publisher corrects them), so q_low and the
            chunk's time origin are taken there, and every step is sent ``action_s`` before
            its time. False: the stamps are the arrival time and the steps are sent at
            their time, so they take effect ``action_s`` late.
    """

    camera_s: float = 0.0
    action_s: float = 0.0
    matched: bool = True

    def calibration(self):
        """The :class:`~services.policy.latency.LatencyCalibration` the service runs with."""
        from services.policy.latency import LatencyCalibration

        return LatencyCalibration(robot_action_s=self.action_s if self.matched else 0.0)


def with_keypoints(demo: Demonstration, num_keypoints: int) -> Demonstration:
    """The demonstration as a capture in a smaller layout records it: its frames' first
    ``num_keypoints`` keypoints (layouts extend each other: K7 is K5 and the knees)."""
    k = num_keypoints
    if k > len(demo.frames[0].pos_m):
        raise ValueError(f"a K{len(demo.frames[0].pos_m)} demonstration has no K{k} layout")
    frames = [
        dataclasses.replace(f, pos_m=f.pos_m[:k], quat=f.quat[:k], valid=f.valid[:k])
        for f in demo.frames
    ]
    return dataclasses.replace(demo, frames=frames)


class DemonstrationOracle:
    """The deployment path's upper bound: a stand-in policy whose chunk is the seed's
    demonstration's own future, as the dataset encodes a row's action.

    The demonstration's time t [s] is that since ``start_ns`` (the first observation of a
    trial). At an observation t_obs, its keypoints are the forward kinematics of the
    demonstration retargeted as the bridge does (``skr_arm``'s retargeter,
    :func:`deploy.bridge.retarget_config`, from its first frame), at t and at the chunk
    steps t + (h+1) dt, h = 0 … H-1 (held at the demonstration's end); the chunk is eq.
    rel_action of those in the pelvis frame at t (:func:`~services.policy.action.encode_chunk`,
    in ``action_frame``), with the demonstration's measured gripper widths at the first
    frame at or after each step time. The images and the q_low history
    are ignored. Its surface is the policy service's (``cfg``, ``eval()``, ``sample``,
    ``keypoint_box``: None, its chunks are the demonstration's own); it takes the
    observation time (``takes_observation_time``).

    Args:
        demo: The seed's demonstration.
        start_ns: The observation time that is the demonstration's t = 0 [ns] (default: a
            trial's first, ``LEAD_IN_S`` after the lockstep's start).
        image_size: Side of the wrist images the trial renders [px] (unused by the oracle).
        action_frame: The chunks' action frame (``PolicyConfig.action_frame``).
    """

    takes_observation_time = True
    keypoint_box = None

    def __init__(
        self,
        demo: Demonstration,
        start_ns: int | None = None,
        image_size: int = 96,
        action_frame: ActionFrame = "keypoint",
    ):
        from common.g1 import layout
        from common.kinematics import G1Kinematics
        from services.controller.loop import LOCKSTEP_T0_NS
        from services.policy.config import PolicyConfig
        from services.retarget.base import make_retargeter
        from services.retarget.offline import SkrTrack

        k = len(demo.frames[0].pos_m)
        self.cfg = PolicyConfig(num_keypoints=k, image_size=image_size, action_frame=action_frame)
        self.demo = demo
        self.start_ns = (
            LOCKSTEP_T0_NS + int(round(LEAD_IN_S * 1e9)) if start_ns is None else start_ns
        )
        bridge = retarget_config(CONTROLLER_VARIANT, demo.frames[0]).retargeter
        self.track = SkrTrack(demo.frames, retargeter=make_retargeter(bridge))
        self._kin, self._keypoints = G1Kinematics(), layout(k)

    def eval(self) -> DemonstrationOracle:
        return self

    def keypoints_at(self, t_s: float) -> np.ndarray:
        """(K, 4, 4) world keypoint poses of the retargeted demonstration at ``t_s`` [s]."""
        q = self.track.q_at(float(np.clip(t_s, 0.0, self.track.duration_s)))
        config = self._kin.configuration(q[7:], q[:3], q[3:7])
        return self._kin.keypoint_poses(config, self._keypoints)

    def sample(self, images, q_low, steps=None, generator=None, *, t_obs_ns: int):
        """(1, H, K*9+2) the demonstration's chunk observed at ``t_obs_ns`` (class docstring)."""
        import torch

        from services.policy.action import encode_chunk, in_pelvis_frame

        t = (t_obs_ns - self.start_ns) * 1e-9
        ts = t + (np.arange(self.cfg.horizon) + 1) * self.cfg.step_dt_s
        query = self.keypoints_at(t)
        future = np.stack([self.keypoints_at(x) for x in ts])
        i = np.minimum(np.searchsorted(self.demo.t_s, ts), len(self.demo.t_s) - 1)
        pelvis = query[0]
        chunk = encode_chunk(
            in_pelvis_frame(query, pelvis),
            in_pelvis_frame(future, pelvis),
            self.demo.widths_m[i],
            pelvis[:3, :3],
            self.cfg.action_frame,
        )
        return torch.from_numpy(chunk)[None]


def first_reference(demo: Demonstration):
    """The :class:`~common.messages.Reference` a trial stands on before its first chunk:
    the demonstration's first keypoint frame retargeted as the bridge does (``skr_arm``'s
    retargeter, :func:`deploy.bridge.retarget_config`), stamped 0."""
    from common.messages import Reference
    from services.retarget.base import make_retargeter

    bridge = make_retargeter(retarget_config(CONTROLLER_VARIANT, demo.frames[0]).retargeter)
    q0 = bridge.retarget(demo.frames[0]).q  # 36-D
    return Reference(stamp_ns=0, root_pos_m=q0[:3], root_quat=q0[3:7], joint_pos=q0[7:])


def camera_offsets(model, a, b) -> np.ndarray:
    """(2, 2): per wrist camera (left, right), the angle [deg] and the distance [cm] between
    its pose in ``a`` and in ``b`` (two MjData of ``model``, posed; kinematics run here)."""
    import mujoco

    from common.geometry import rotation_angle

    for d in (a, b):
        mujoco.mj_kinematics(model, d)
        mujoco.mj_camlight(model, d)
    out = np.zeros((2, 2))
    for i, side in enumerate(("left", "right")):
        c = model.camera(f"{side}_wrist").id
        angle = rotation_angle(a.cam_xmat[c].reshape(3, 3), b.cam_xmat[c].reshape(3, 3))
        out[i] = np.degrees(angle), 100.0 * np.linalg.norm(a.cam_xpos[c] - b.cam_xpos[c])
    return out


def trial(
    task: str,
    seed: int,
    policy,
    demo: Demonstration,
    retargeter: str = "skr",
    max_s: float | None = None,
    executed_steps: int = 16,
    calibration: str | None = None,
    latency: InjectedLatency | None = None,
    reference_cameras: bool = False,
) -> dict:
    """One closed-loop trial (module docstring); its figures.

    Args:
        policy: A loaded :class:`~services.policy.diffusion.DiffusionPolicy` (eval mode), or
            the seed's :class:`DemonstrationOracle`.
        demo: The seed's demonstration (:func:`~benchmarks.task_replay.demonstrate`): its
            first keypoint frame (the standing pose), the objects it moves (the failure
            causes) and its duration.
        retargeter: The deployment retargeter (``skr``; ``gmr`` the ablation).
        max_s: Trial length after the lead-in [s] (None: 1.5 × the demonstration's).
        executed_steps: Chunk steps executed before the next observation.
        calibration: Latency calibration JSON (its ``robot_action_s`` schedules the steps).
        latency: Injected camera and action latencies (None: none); the service's
            calibration is then theirs, so ``calibration`` must be None.
        reference_cameras: Render the wrist views with the robot posed at the reference last
            sent (the ``reference_cameras`` ablation).

    Returns:
        ``success``, ``fell``, ``cause``, ``time_to_success_s`` (None on failure), reach
        and rise per moved object, ``chunks``, ``latency_ms`` per chunk (observation to
        chunk), ``references`` and ``gripper_commands`` (pushed to the controller and the
        grippers), ``robot_commands`` (joint commands the robot received),
        ``gripper_command_m`` (the last gripper command) and ``gripper_ctrl_m`` (the
        grippers' servo targets at the end), ``held``, ``limited``, ``dropped_steps``,
        ``measured_frame`` (chunks decoded against the measured keypoints: no reference),
        ``clamped_steps`` (steps whose targets the policy's keypoint box bounded),
        ``camera_error`` (median over observations and sides of the angle [deg] and the
        distance [cm] between the robot's wrist cameras and those of the robot posed at
        the reference last sent; None before the first).
    """
    import mujoco
    import tyro

    from common.errors import BifrostError
    from common.messages import Reference
    from common.wrist_camera import jpeg_frame
    from services.controller.loop import LOCKSTEP_T0_NS, ControllerCore, run_lockstep
    from services.policy.config import ServiceConfig
    from services.policy.service import PolicyService
    from services.retarget.service import ChunkExecutor, RetargetConfig, reference_of
    from services.robot.mujoco_sim import MujocoSimRobot
    from world.camera import WristCamera
    from world.fisheye import FisheyeLens
    from world.g1_sim import SimConfig
    from world.tasks import make_task

    pcfg = policy.cfg
    rc = tyro.cli(RetargetConfig, args=list(deployment_args(retargeter, pcfg.num_keypoints)))
    cfg = controller_config(CONTROLLER_VARIANT)
    executor = ChunkExecutor(rc)
    standing = first_reference(demo)
    q0 = standing.as_vector()
    executor.retargeter.reset(q0)
    max_s = 1.5 * demo.duration_s if max_s is None else max_s
    clock = {"sim_ns": LOCKSTEP_T0_NS, "wall0": None}

    def now() -> int:  # the simulator's clock, advanced by the wall time since wall0
        wall0 = clock["wall0"]
        extra = 0 if wall0 is None else int((time.perf_counter() - wall0) * 1e9)
        return clock["sim_ns"] + extra

    if latency is not None and calibration is not None:
        raise ValueError("injected latencies bring their own calibration: give one or the other")
    service = PolicyService(
        ServiceConfig(checkpoint="", calibration=calibration, executed_steps=executed_steps),
        policy=policy,
        clock=now,
        calibration=None if latency is None else latency.calibration(),
    )
    latency = latency or InjectedLatency()
    action_ns = int(round(latency.action_s * 1e9))
    seen = collections.deque()  # (t [s], qpos): what the wrist cameras show camera_s later
    outbox = collections.deque()  # (effect time [s], Reference | None, widths [m] | None)
    period_s = executed_steps * pcfg.step_dt_s
    fig = collections.Counter()
    latency_ms: list[float] = []
    pending: list = []  # (ready time [s], chunk)
    next_obs_s = LEAD_IN_S
    last_grip = np.full(2, np.nan)  # the last gripper command [m]
    last_ref: Reference | None = None  # the reference last sent (reference_cameras)
    camera_error: list[np.ndarray] = []  # per observation, (2 sides, [deg, cm])
    spawn = stance_spawn(q0)
    with MujocoSimRobot(SimConfig(task=task, task_seed=seed, init_base_xy_yaw=spawn)) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None  # connected
        reach = Reach(m, d, demo.moved)
        d_cam, d_ref = mujoco.MjData(m), mujoco.MjData(m)
        camera = WristCamera(m, FisheyeLens(size_px=pcfg.image_size))
        pose = RobotPose(m)

        def observe(t_s: float, state) -> None:
            clock["wall0"] = time.perf_counter()
            while len(seen) > 1 and seen[1][0] <= t_s - latency.camera_s + 1e-9:
                seen.popleft()
            d_cam.qpos[:] = seen[0][1]
            if last_ref is not None:
                pose.set(d_ref, last_ref.as_vector())
                camera_error.append(camera_offsets(m, d_cam, d_ref))
            if reference_cameras and last_ref is not None:
                pose.set(d_cam, last_ref.as_vector())
            shown_ns = clock["sim_ns"] - int(round(latency.camera_s * 1e9))
            mujoco.mj_kinematics(m, d_cam)
            mujoco.mj_camlight(m, d_cam)
            frames = []
            for side in ("left", "right"):
                stamp_ns = shown_ns if latency.matched else clock["sim_ns"]
                frames.append(jpeg_frame(camera.render(d_cam, side), side, stamp_ns, JPEG_QUALITY))
            try:
                chunk = service.predict(frames[0], frames[1], state)
            except BifrostError as err:  # refused (every step late): observed again next period
                fig[f"refused_{type(err).__name__}"] += 1
                return
            finally:
                ready_ns = now()
                clock["wall0"] = None
            latency_ms.append((ready_ns - clock["sim_ns"]) * 1e-6)
            pending.append(((ready_ns - LOCKSTEP_T0_NS) * 1e-9, chunk))

        def sent(t_s: float):
            """What the retarget service sends at ``t_s``: (Reference | None, widths | None)."""
            step = executor.due_step(clock["sim_ns"])
            if step is not None:
                fig["gripper_commands"] += 1
                ref = None
                if step.result is not None:
                    fig["references"] += 1
                    ref = reference_of(step.stamp_ns, step.result)
                return ref, step.width_m
            if executor.chunk is None:  # stand until the first chunk takes effect
                return dataclasses.replace(standing, stamp_ns=clock["sim_ns"]), None
            return None, None

        def reference_at(t_s: float):
            nonlocal next_obs_s, last_ref
            clock["sim_ns"] = LOCKSTEP_T0_NS + int(round(t_s * 1e9))
            seen.append((t_s, d.qpos.copy()))
            state = dataclasses.replace(robot.read_state(), stamp_ns=clock["sim_ns"])
            service.on_state(state)
            while pending and pending[0][0] <= t_s:
                executor.new_chunk(pending.pop(0)[1])
                fig["chunks"] += 1
            if t_s >= next_obs_s and not pending:
                observe(t_s, state)
                next_obs_s = max([t_s + period_s] + [p[0] for p in pending])
            ref, width = sent(t_s)
            if ref is not None:
                service.on_reference(ref)  # the bus's retarget/reference, as it is sent
                last_ref = ref
            outbox.append((t_s + latency.action_s, ref, width))
            effect = None  # the reference the controller gets now, stamped action_s later
            while outbox and outbox[0][0] <= t_s + 1e-9:
                _, ref, width = outbox.popleft()
                if width is not None:
                    robot.command_grippers(width)
                    last_grip[:] = width
                if ref is not None:
                    effect = dataclasses.replace(ref, stamp_ns=ref.stamp_ns + action_ns)
            return effect

        def on_tick(k: int, cmd, info) -> None:
            reach.update(d)

        core = ControllerCore(cfg)
        task_obj = make_task(task)
        t, fell, success_s = 0.0, False, None
        # Whole ticks: a remainder shorter than half a tick would run none, forever.
        k, end_k = 0, int(np.ceil((LEAD_IN_S + max_s) / cfg.dt_s - 1e-9))
        seg_k = int(round(SEGMENT_S / cfg.dt_s))
        while k < end_k:
            t0 = k * cfg.dt_s
            r = run_lockstep(
                robot,
                lambda s, t0=t0: reference_at(t0 + s),
                min(seg_k, end_k - k) * cfg.dt_s,
                cfg,
                core=core,
                on_tick=on_tick,
                t0_ns=LOCKSTEP_T0_NS + int(round(t0 * 1e9)),
            )
            k += r.ticks
            t = k * cfg.dt_s
            fell = fell or bool(r.fell)
            mujoco.mj_forward(m, d)
            if t > LEAD_IN_S and task_obj.success(m, d):
                success_s = t - LEAD_IN_S
                break
            if fell:
                break
        camera.close()
        gripper_ctrl = [
            round(float(d.ctrl[m.actuator(f"{side}_gripper").id]), 4) for side in ("left", "right")
        ]
        commands = robot.commands_received
    ok = success_s is not None
    camera_error_median = None
    if camera_error:
        deg, cm = np.median(np.concatenate(camera_error), axis=0)
        camera_error_median = {"deg": round(float(deg), 1), "cm": round(float(cm), 1)}
    return {
        "success": ok,
        "fell": fell,
        "cause": reach.cause(task, ok, fell),
        "time_to_success_s": None if success_s is None else round(success_s, 2),
        **reach.figures(),
        "chunks": fig["chunks"],
        "latency_ms": [round(v, 1) for v in latency_ms],
        "references": fig["references"],
        "gripper_commands": fig["gripper_commands"],
        "robot_commands": commands,
        "gripper_command_m": [round(float(w), 4) for w in last_grip],
        "gripper_ctrl_m": gripper_ctrl,
        "held": executor.held,
        "limited": executor.limited,
        "dropped_steps": executor.dropped + service.stats["dropped_steps"],
        "measured_frame": service.stats["measured_frame"],
        "clamped_steps": service.stats["clamped_steps"],
        "camera_error": camera_error_median,
        "refused": {k[8:]: v for k, v in fig.items() if k.startswith("refused_")},
        "sim_s": round(t, 2),
    }


def realtime_profile(
    task: str,
    seed: int,
    spawn: tuple[float, float, float],
    retargeter: str,
    num_keypoints: int,
    image_size: int,
):
    """The supervisor profile of a live trial: the ``sim-deploy`` profile without its policy
    program (the trial runs the policy service, after the lead-in): the robot bridge's
    MuJoCo G1 in the task instance, spawned at ``spawn`` (x, y [m], yaw [rad]: the lockstep
    trial's :func:`~benchmarks.task_replay.stance_spawn`), its wrist cameras in the same
    world at the policy's ``image_size`` [px], the retarget service with
    :func:`deployment_args`, the controller with the ``skr_arm`` arguments."""
    from bifrost_cli.profiles import get_profile

    base = get_profile("sim-deploy")
    programs = tuple(p for p in base.programs if p != "policy")
    args = {
        "robot": (
            "robot:mujoco",
            "--robot.task",
            task,
            "--robot.task-seed",
            str(seed),
            "--robot.init-base-xy-yaw",
            *(repr(float(v)) for v in spawn),
        ),
        "cameras": (
            "camera:sim",
            "--camera.sim.task",
            task,
            "--camera.sim.task-seed",
            str(seed),
            "--camera.size-px",
            str(image_size),
        ),
        "retarget": deployment_args(retargeter, num_keypoints),
        "controller": controller_args(CONTROLLER_VARIANT),
    }
    return dataclasses.replace(
        base,
        description=f"{base.description}, in the {task} world (seed {seed}), the policy apart",
        programs=programs,
        args={k: v for k, v in {**base.args, **args}.items() if k in programs},
    )


def realtime_trial(
    task: str,
    seed: int,
    policy,
    demo: Demonstration,
    run_dir: str,
    retargeter: str = "skr",
    max_s: float | None = None,
    executed_steps: int = 16,
    calibration: str | None = None,
    up_timeout_s: float = 120.0,
) -> dict:
    """One closed-loop trial live, in real time over a real Zenoh bus (``--realtime``).

    The stack of :func:`realtime_profile` runs under supervisord in ``run_dir`` (router,
    robot bridge, wrist cameras, retarget service in deployment mode, controller, status:
    each its own process). This process publishes the lockstep trial's standing reference
    (the demonstration's first, as the bridge retargets it) on ``retarget/reference`` at
    50 Hz for ``LEAD_IN_S``, then runs the policy service
    (:meth:`~services.policy.service.PolicyService.run`, on its own bus session, at
    SCHED_FIFO 30 where allowed) until the trial ends; the standing reference stops when
    the retarget service's first reference (a chunk's step) is on the bus. The robot's
    states (every ~20 ms) give the reach and, every ``SEGMENT_S``, the task's predicate
    (:func:`deploy.demo.robot_success`, velocities over ``VELOCITY_WINDOW_S``); a fall is
    the controller's fall fault. The trial ends on
    success, on a fall, or ``max_s`` after the policy started. What differs from lockstep:
    the latencies are the host's (rendering, the bus, inference on a core shared with the
    services), not applied ones, and the cameras publish at their own rate.

    ``policy``: as :func:`trial`'s; a :class:`DemonstrationOracle`'s time 0 is set to the
    policy service's start.

    Returns:
        :func:`trial`'s figures that a live run has (``camera_error`` None; ``refused``,
        the observations the policy service refused, a count), ``errors`` (each live
        service's error counts during the trial: the retarget service's held steps as
        ``ResidualError``, its dropped ones as ``StepDropped``) and ``wall_s``.

    Raises:
        BifrostError: the stack did not come up, or no robot state came.
        StaleError: the robot's states stopped for a second.
    """
    import threading

    from benchmarks.task_replay import errors_since, live_stack, service_errors
    from bifrost_cli import fetch_json
    from common.messages import now_ns
    from common.realtime import Ticker, set_rt_priority
    from common.topics import ACTION_CHUNK, REFERENCE
    from deploy.demo import VELOCITY_WINDOW_S, in_thread, robot_success
    from services.policy.config import ServiceConfig
    from services.policy.service import PolicyService
    from world.g1_sim import SimConfig, SimScene

    t0 = time.monotonic()
    pcfg = policy.cfg
    standing = first_reference(demo)
    max_s = 1.5 * demo.duration_s if max_s is None else max_s
    profile = realtime_profile(
        task,
        seed,
        stance_spawn(standing.as_vector()),
        retargeter,
        pcfg.num_keypoints,
        pcfg.image_size,
    )
    scene = SimScene(SimConfig(task=task, task_seed=seed))  # the robot's world
    stop = threading.Event()
    latency_ms: list[float] = []  # per chunk on the bus: arrival - its observation stamp
    session = "task_eval"  # this process's bus session, the standing reference's source
    driven = threading.Event()  # the retarget service's first reference is on the bus

    def on_chunk(chunk) -> None:
        latency_ms.append((now_ns() - chunk.stamp_ns) * 1e-6)

    def on_reference(ref) -> None:
        if ref.source != session:
            driven.set()

    def stand(pub) -> None:
        set_rt_priority(_LIVE_PRIORITY, "task_eval stand")
        ticker = Ticker(_STAND_PERIOD_S)
        while not stop.is_set() and not driven.is_set():
            pub.put(dataclasses.replace(standing, stamp_ns=now_ns()))
            ticker.wait(stop)

    def act(service) -> None:
        set_rt_priority(_LIVE_PRIORITY, "task_eval policy")
        service.run(stop)

    with live_stack(profile, run_dir, session, up_timeout_s) as live:
        try:
            live.bus.subscriber(ACTION_CHUNK, callback=on_chunk)
            live.bus.subscriber(REFERENCE, callback=on_reference)
            cfg = ServiceConfig(
                checkpoint="",
                bus=live.bus_cfg,
                calibration=calibration,
                executed_steps=executed_steps,
            )
            service = PolicyService(cfg, policy=policy)
            before = service_errors(live.url)
            scene.set_state(live.states.latest(1.0))
            reach = Reach(scene.model, scene.data, demo.moved)
            in_thread(stand, live.bus.publisher(REFERENCE))
            policy_at = time.monotonic() + LEAD_IN_S
            next_check = policy_at + SEGMENT_S
            acting: tuple | None = None  # the policy's thread and its outcome
            recent: collections.deque = collections.deque()  # the last window's states
            window_ns = int(round(VELOCITY_WINDOW_S * 1e9))
            success_s, fell = None, False
            while acting is None or time.monotonic() < policy_at + max_s:
                now = time.monotonic()
                if acting is None and now >= policy_at:
                    if isinstance(policy, DemonstrationOracle):
                        policy.start_ns = now_ns()
                    acting = in_thread(act, service)
                state = live.states.latest(1.0)
                scene.set_state(state)
                reach.update(scene.data)
                if not recent or state.stamp_ns > recent[-1].stamp_ns:
                    recent.append(state)
                while len(recent) > 2 and recent[1].stamp_ns <= state.stamp_ns - window_ns:
                    recent.popleft()
                if acting is not None and now >= next_check:
                    next_check += SEGMENT_S
                    if "error" in acting[1]:
                        raise acting[1]["error"]
                    falls = fetch_json(live.url, "/services/controller")["errors"].get("fall", 0)
                    if falls > before["controller"].get("fall", 0):
                        fell = True
                        break
                    if len(recent) > 1 and robot_success(scene, task, recent[0], state)[0]:
                        success_s = now - policy_at
                        break
                time.sleep(0.02)
            errors = errors_since(before, service_errors(live.url))
        finally:
            stop.set()
        if acting is not None:
            acting[0].join(5.0)
    ok = success_s is not None
    return {
        "success": ok,
        "fell": fell,
        "cause": reach.cause(task, ok, fell),
        "time_to_success_s": None if success_s is None else round(success_s, 2),
        **reach.figures(),
        "chunks": service.stats["chunks"],
        "latency_ms": [round(v, 1) for v in latency_ms],
        "refused": service.stats["refused"],
        "dropped_steps": service.stats["dropped_steps"],
        "measured_frame": service.stats["measured_frame"],
        "clamped_steps": service.stats["clamped_steps"],
        "camera_error": None,
        "errors": errors,
        "wall_s": round(time.monotonic() - t0, 1),
    }


def measure(
    task: str,
    checkpoint: str | None,
    seeds: int,
    first_seed: int = 0,
    ablations: tuple[str, ...] = (),
    max_s: float | None = None,
    executed_steps: int = 16,
    calibration: str | None = None,
    k5_checkpoint: str | None = None,
    camera_delay_s: float = 0.0,
    action_delay_s: float = 0.0,
    oracle_action_frame: ActionFrame = "keypoint",
    realtime_run_dir: str | None = None,
) -> dict:
    """The trials of seeds ``first_seed`` … ``first_seed + seeds - 1`` with SKR at
    deployment and with each ablation; the task's figures (module docstring).
    ``realtime_run_dir``: each seed also runs live (:func:`realtime_trial`, the stack's
    run directory), its figures under ``realtime_``.
    ``checkpoint`` None: each seed's :class:`DemonstrationOracle` in place of a policy
    (and of ``k5_checkpoint``'s), its chunks in ``oracle_action_frame``. Nonzero delays are
    injected into every variant's trials (:class:`InjectedLatency`), matched but for
    ``no_latency_match``'s."""
    from common.errors import BifrostError
    from services.policy.train import load_policy

    unknown = set(ablations) - set(ABLATIONS)
    if unknown:
        raise ValueError(f"unknown ablations {sorted(unknown)}; valid: {', '.join(ABLATIONS)}")
    if "k5" in ablations and (checkpoint is None) != (k5_checkpoint is None):
        raise ValueError("the k5 ablation of a policy needs its K5 policy (k5_checkpoint)")
    injected = camera_delay_s > 0 or action_delay_s > 0
    if "no_latency_match" in ablations and not injected:
        raise ValueError("the no_latency_match ablation needs injected delays (camera, action)")
    if injected and realtime_run_dir is not None:
        raise ValueError("a live trial has the host's latencies: inject none with --realtime")
    policies = {
        name: None if path is None else load_policy(path, "cpu")
        for name, path in (("skr", checkpoint), ("k5", k5_checkpoint))
    }
    live = () if realtime_run_dir is None else ("realtime",)
    runs: dict[str, list[dict]] = {name: [] for name in ("skr", *ablations, *live)}
    t_start = time.monotonic()
    for j, seed in enumerate(range(first_seed, first_seed + seeds)):
        demo = demonstrate(task, seed)
        if "k5" in ablations and len(demo.frames[0].pos_m) != 7:
            raise ValueError(f"the k5 ablation needs a K7 task; {task} is demonstrated in K5")
        for name, rs in runs.items():
            shown = with_keypoints(demo, 5) if name == "k5" else demo
            policy = policies["k5" if name == "k5" else "skr"]
            acting = (
                DemonstrationOracle(shown, action_frame=oracle_action_frame)
                if policy is None
                else policy
            )
            retargeter = "gmr" if name == "gmr" else "skr"
            latency = (
                InjectedLatency(camera_delay_s, action_delay_s, name != "no_latency_match")
                if injected
                else None
            )
            if name == "realtime":
                assert realtime_run_dir is not None  # the variant runs only with one
                try:
                    res = realtime_trial(
                        task,
                        seed,
                        acting,
                        shown,
                        realtime_run_dir,
                        "skr",
                        max_s,
                        executed_steps,
                        calibration,
                    )
                except BifrostError as err:  # a stack that failed: counted, the rest goes on
                    res = {"success": False, "fell": False, "cause": LIVE_FAILED}
                    res["error"] = f"{type(err).__name__}: {err}"
            else:
                res = trial(
                    task,
                    seed,
                    acting,
                    shown,
                    retargeter,
                    max_s,
                    executed_steps,
                    calibration,
                    latency,
                    reference_cameras=name == "reference_cameras",
                )
            res["seed"], res["demo_success"] = seed, demo.success
            rs.append(res)
            brief = {k: v for k, v in res.items() if k != "latency_ms"}
            lat = res.get("latency_ms")
            brief["latency_ms_p50"] = round(float(np.median(lat)), 1) if lat else None
            print(f"  {task} seed {seed} {name}: {json.dumps(brief)}", flush=True)
        done = j + 1
        eta = (time.monotonic() - t_start) / done * (seeds - done)
        print(f"  {task}: {done}/{seeds} seeds, ETA {eta:.0f} s", flush=True)
    out: dict = {"oracle": checkpoint is None}
    for name, rs in runs.items():
        key = "" if name == "skr" else f"{name}_"
        out[f"{key}success"] = sum(r["success"] for r in rs) / seeds
        out[f"{key}falls"] = sum(r["fell"] for r in rs)
        times = [r["time_to_success_s"] for r in rs if r["success"]]
        out[f"{key}mean_time_to_success_s"] = round(float(np.mean(times)), 2) if times else None
        out[f"{key}causes"] = dict(collections.Counter(r["cause"] for r in rs if r["cause"]))
        ran = [r for r in rs if r["cause"] != LIVE_FAILED]  # the figures of the trials that ran
        out[f"{key}reach_m_median"] = {
            obj: round(float(np.median([r["reach_m"][obj] for r in ran])), 3)
            for obj in (ran[0]["reach_m"] if ran else ())
        }
        out[f"{key}clamped_steps_median"] = (
            float(np.median([r["clamped_steps"] for r in ran])) if ran else None
        )
        errs = [r["camera_error"] for r in ran if r["camera_error"] is not None]
        out[f"{key}camera_error_median"] = (
            {u: round(float(np.median([e[u] for e in errs])), 1) for u in ("deg", "cm")}
            if errs
            else None
        )
        lat = [v for r in ran for v in r["latency_ms"]]
        out[f"{key}latency_ms"] = (
            {"p50": round(float(np.median(lat)), 1), "max": round(float(np.max(lat)), 1)}
            if lat
            else None
        )
    out["n"] = seeds
    out["wall_s"] = round(time.monotonic() - t_start, 1)
    return out


def main() -> None:
    from benchmarks.task_demos import per_task

    ap = argparse.ArgumentParser(description="closed-loop trials of a policy or the oracle")
    acting = ap.add_mutually_exclusive_group(required=True)
    acting.add_argument(
        "--checkpoint",
        nargs="+",
        help="policy checkpoint (best.pt); one per task, in --tasks order",
    )
    acting.add_argument(
        "--oracle",
        action="store_true",
        help="the seed's demonstration as the predicted chunks (the deployment path's bound)",
    )
    ap.add_argument("--seeds", type=int, default=20, help="trials per task")
    ap.add_argument(
        "--first-seed", type=int, default=0, help="seeds first … first + N - 1 (held out)"
    )
    ap.add_argument(
        "--ablations", nargs="*", default=[], choices=ABLATIONS, help="module docstring"
    )
    ap.add_argument(
        "--k5-checkpoint", nargs="+", help="the k5 ablation's K5 policies, in --tasks order"
    )
    ap.add_argument(
        "--max-s", type=float, default=None, help="trial length [s] (default 1.5 × the demo's)"
    )
    ap.add_argument(
        "--oracle-action-frame",
        default="keypoint",
        choices=ACTION_FRAMES,
        help="the oracle's chunks' action frame (a policy's is its checkpoint's)",
    )
    ap.add_argument("--executed-steps", type=int, default=16, help="chunk steps per observation")
    ap.add_argument("--calibration", default=None, help="latency JSON (robot_action_s)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument(
        "--camera-delay-s", type=float, default=0.0, help="injected wrist camera latency [s]"
    )
    ap.add_argument("--action-delay-s", type=float, default=0.0, help="injected action latency [s]")
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="each seed also live, in real time over a real bus (realtime_trial)",
    )
    ap.add_argument(
        "--run-dir",
        default="run/task_eval",
        help="--realtime: the live stack's run directory (supervisord's socket and logs)",
    )

    def run_task(task: str, a: argparse.Namespace) -> dict:
        import torch

        torch.set_num_threads(a.threads)
        for flag, paths in (("--checkpoint", a.checkpoint), ("--k5-checkpoint", a.k5_checkpoint)):
            if paths is not None and len(paths) != len(a.tasks):
                raise SystemExit(f"{flag}: {len(paths)} for {len(a.tasks)} tasks: one per task")
        ckpt = None if a.checkpoint is None else a.checkpoint[a.tasks.index(task)]
        k5 = None if a.k5_checkpoint is None else a.k5_checkpoint[a.tasks.index(task)]
        try:
            return measure(
                task,
                ckpt,
                a.seeds,
                a.first_seed,
                tuple(a.ablations),
                a.max_s,
                a.executed_steps,
                a.calibration,
                k5,
                a.camera_delay_s,
                a.action_delay_s,
                a.oracle_action_frame,
                a.run_dir if a.realtime else None,
            )
        except ValueError as err:
            raise SystemExit(f"task_eval: {err}") from None

    def line(task: str, r: dict, a: argparse.Namespace) -> str:
        abl = "".join(
            f", {x} {r[f'{x}_success']:.0%} (falls {r[f'{x}_falls']})"
            for x in (*a.ablations, *(["realtime"] if a.realtime else []))
        )
        return (
            f"{task:12s} {'oracle ' if r['oracle'] else ''}"
            f"success {r['success']:.0%} of {r['n']}, falls {r['falls']}, "
            f"mean time to success {r['mean_time_to_success_s']} s, causes {r['causes']}, "
            f"closest approach (median) {r['reach_m_median']} m, "
            f"latency {r['latency_ms']} ms{abl}"
        )

    per_task(ap, run_task, line, tasks=["pick_place"])


if __name__ == "__main__":
    main()
