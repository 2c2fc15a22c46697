"""``make demo``: a task demonstrated, then replayed on the simulated G1, recorded, summarised.

Starts the ``sim`` profile under supervisord with the robot bridge and the operator view in
the task's world (``--robot.task``/``--sim.task`` and the seed: the G1 with its grippers,
the table, the plate, the bread and its distractors) and without the scripted walk
(``capture``), then:

1. **Demonstration.** The robot-free demonstrator (capture ``source:task``, run in this
   process) does one demonstration of the instance in its own world, with its free
   grippers and wrist cameras; it starts and stops the recorder's episode itself (task,
   seed, layout, its own success). The live stack retargets it as it comes (SKR, the
   controller, the bridge): the G1 follows it in the robot's world.
2. **Replay.** The robot bridge, the controller and retarget are restarted (the G1 and the
   objects back where the instance starts them), a second episode is recorded, and the
   demonstration's recording is replayed onto the bus (``bifrost replay FILE --restamp
   --keys 'bifrost/g1/capture/**'``): the capture streams only (keypoints, gripper widths,
   wrist images), never a recorded reference, command or state, re-stamped to the
   replay's clock so that they pass the live gate and guards as a new demonstration. The
   live retarget turns the keypoints into references and the widths into gripper
   commands, the controller and the bridge execute them: the demonstration, done by the
   robot.

``tail_s`` after each phase's last input the task's predicate is evaluated on the robot's
world (:func:`robot_success`), and the phase ends (the recording stops, the robot is
restarted or the stack stopped) before the controller's hold runs out. Then the stack
stops, each recording is exported for Foxglove Studio (``<recording>.foxglove.mcap``:
keypoints, the robot's links, wrist images, widths and the world's objects) and the demo
prints where everything went, the demonstrator's and the robot's task results, and per
recording the messages and rates per topic, the controller's tracking error and whether
the robot stayed up.

    python -m deploy.demo [--task pick_place] [--seed 0] [--run-dir run/demo] [--no-replay]
"""

from __future__ import annotations

import collections
import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # the demonstrator's wrist cameras, headless

import numpy as np  # noqa: E402
import tyro  # noqa: E402

from bifrost_cli import down, fetch_json, fetch_status, format_status, up  # noqa: E402
from bifrost_cli.cli import bus_from_run_dir  # noqa: E402
from bifrost_cli.profiles import Profile, get_profile  # noqa: E402
from bifrost_cli.supervisor import RunDir  # noqa: E402
from common.bus import Bus, BusConfig, Subscriber  # noqa: E402
from common.errors import BifrostError, ConfigError, MessageError, StaleError  # noqa: E402
from common.messages import Heartbeat, RobotState, decode  # noqa: E402
from common.realtime import set_rt_priority  # noqa: E402
from common.recording import recorder_command  # noqa: E402
from common.topics import HEARTBEAT, REFERENCE, ROBOT_STATE, topic_for_key  # noqa: E402
from deploy.bridge import (  # noqa: E402
    LEAD_IN_S,
    check_task_and_bridge,
    controller_args,
    retarget_args,
)
from services.capture.task import TaskConfig, TaskDemo  # noqa: E402
from world.g1_sim import SimConfig, SimScene  # noqa: E402

__all__ = [
    "DemoConfig",
    "Phase",
    "demo_profile",
    "in_thread",
    "main",
    "robot_success",
    "run_demonstrator",
    "summarize",
    "wait_up",
]

FALLEN_BELOW_M = (
    0.30  # a pelvis lower than this means the G1 is on the floor (the crouch goes to ~0.5 m) [m]
)
_RESTARTED = ("robot", "controller", "retarget")  # the programs phase 2 restarts, in start order
VELOCITY_WINDOW_S = 0.1  # the two states the predicate's velocities come from, this far apart [s]
_MOVED_M = 0.02  # an object that moved farther than this is listed [m]
# SCHED_FIFO priority of the demonstrator and of the replay (threads of this process): the
# control path's input, below SKR's 30 (bifrost_cli/profiles.py); at normal priority the
# 90 Hz keypoints starve behind the FIFO services on a loaded host.
_INPUT_PRIORITY = 25


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the demo.

    Attributes:
        task: The task demonstrated (``world.tasks.available_tasks()``).
        seed: Its instance (object poses), the same in the demonstrator's and the robot's world.
        bridge: The retargeter's and the controller's settings (:mod:`deploy.bridge`):
            ``skr_arm``, SKR with the controller's arm correction, does the tasks on the G1
            that the plain ``skr`` does not.
        replay: Replay the demonstration onto the restarted robot (phase 2).
        tail_s: Time the robot gets after a phase's last input before its predicate [s];
            less than the controller's ``hold_timeout_s`` (2 s): with no reference the
            controller holds the last pose that long, then damps and the G1 sinks.
        export: Export each recording for Foxglove Studio.
        run_dir: supervisord's run directory (sockets, logs, token).
        up_timeout_s: How long the services may take to be up [s].
    """

    task: str = "pick_place"
    seed: int = 0
    bridge: str = "skr_arm"
    replay: bool = True
    tail_s: float = 1.0
    export: bool = True
    run_dir: str = "run/demo"
    up_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        check_task_and_bridge(self.task, self.bridge)
        if self.tail_s < VELOCITY_WINDOW_S:
            raise ConfigError(f"tail_s must be at least {VELOCITY_WINDOW_S} s, got {self.tail_s}")


def demo_profile(
    task: str,
    seed: int,
    without: tuple[str, ...] = ("capture",),
    args: Mapping[str, tuple[str, ...]] | None = None,
) -> Profile:
    """The ``sim`` profile in the task's world, without the programs ``without`` (the
    demo's: ``capture``, it runs the demonstrator itself): the robot bridge and the
    operator view build the instance, the view shows the handheld (demonstrator's, then
    replayed) wrist images. ``args`` replace the sim profile's arguments of the programs
    they name (the task world's of the robot and the view are added to them)."""
    sim = get_profile("sim")
    base = {**sim.args, **(args or {})}
    world = {
        "robot": (*base.get("robot", ()), "--robot.task", task, "--robot.task-seed", str(seed)),
        "viewer": ("--sim.task", task, "--sim.task-seed", str(seed), "--cameras", "capture"),
    }
    programs = tuple(p for p in sim.programs if p not in without)
    return dataclasses.replace(
        sim,
        description=f"{sim.description}, in the {task} world (seed {seed}),"
        f" without {', '.join(without) or 'nothing'}",
        programs=programs,
        args={k: v for k, v in {**base, **world}.items() if k in programs},
    )


def robot_success(
    scene: SimScene, task: str, before: RobotState, after: RobotState
) -> tuple[bool, dict[str, float]]:
    """The task's predicate on the robot's world in ``after``, and how far each free object
    moved from ``before``'s pose to ``after``'s [m].

    The scene is posed from ``after.sim_qpos``; its velocities are the finite difference to
    ``before.sim_qpos`` over their stamps (``mj_differentiatePos``), so the predicate's
    at-rest tests see the objects' motion.

    Raises:
        ConfigError: a state without ``sim_qpos``, or one of another model than ``scene``'s.
    """
    import mujoco

    from world.tasks import make_task

    for s in (before, after):
        if s.sim_qpos is None or len(s.sim_qpos) != scene.model.nq:
            raise ConfigError(
                f"robot state from {s.source!r} holds no sim_qpos of this scene's model "
                f"({scene.model.nq} values): the predicate needs the simulator's state"
            )
    assert before.sim_qpos is not None and after.sim_qpos is not None  # checked above
    m, d = scene.model, scene.data
    dt_s = (after.stamp_ns - before.stamp_ns) * 1e-9
    if dt_s <= 0:
        raise ConfigError(f"the second state must be the later one (stamps {dt_s:+.3f} s apart)")
    mujoco.mj_differentiatePos(m, d.qvel, dt_s, before.sim_qpos, after.sim_qpos)
    d.qpos[:] = after.sim_qpos
    mujoco.mj_forward(m, d)
    t = make_task(task)
    moved = {}
    for obj in t.objects:
        adr = int(m.jnt_qposadr[m.body(obj.name).jntadr[0]])
        moved[obj.name] = float(
            np.linalg.norm(after.sim_qpos[adr : adr + 3] - before.sim_qpos[adr : adr + 3])
        )
    return t.success(m, d), moved


def summarize(paths: list[Path], robot_id: str) -> dict:
    """Messages and rates per topic, tracking error and whether the robot stayed up, over an
    episode's files."""
    from services.recorder import read_recording

    recs = [read_recording(p) for p in paths]
    counts: collections.Counter[str] = collections.Counter()
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    base_z: list[float] = []
    joint_err: list[float] = []
    for m in (m for rec in recs for m in rec.messages):
        topic = topic_for_key(robot_id, m.topic)
        name = m.topic.split(f"bifrost/{robot_id}/", 1)[-1] if topic else m.topic
        counts[name] += 1
        first.setdefault(name, m.log_time_ns)
        last[name] = m.log_time_ns
        try:
            if topic is not None and topic.msg_type is RobotState:
                state = decode(m.data, RobotState)
                if state.base_pos_m is not None:
                    base_z.append(float(state.base_pos_m[2]))
            elif topic is HEARTBEAT and m.topic.endswith("/controller"):
                beat = decode(m.data, Heartbeat)
                if beat.state == "active" and "joint_error_rad" in beat.info:
                    joint_err.append(float(beat.info["joint_error_rad"]))
        except MessageError:
            counts["undecodable"] += 1
    rates = {
        k: (counts[k] - 1) / ((last[k] - first[k]) * 1e-9)
        for k in counts
        if k in first and last[k] > first[k]
    }
    ends = [e for rec in recs for e in rec.metadata_named("bifrost.episode_end")]
    return {
        "paths": [str(p) for p in paths],
        "finalized": all(r.finalized for r in recs),
        "episode": recs[0].episode() if recs else {},
        "demo_success": next((e["demo_success"] for e in ends if e.get("demo_success")), ""),
        "messages": sum(counts.values()),
        "per_topic": dict(sorted(counts.items())),
        "rates_hz": {k: round(v, 1) for k, v in sorted(rates.items())},
        "mean_joint_error_rad": float(np.mean(joint_err)) if joint_err else None,
        "min_pelvis_height_m": min(base_z) if base_z else None,
        "stayed_up": bool(base_z) and min(base_z) > FALLEN_BELOW_M,
    }


def _print_summary(title: str, s: dict) -> None:
    state = "finalized" if s["finalized"] else "NOT finalized"
    print(f"\n{title}: {', '.join(s['paths'])}  ({state}, {s['messages']} messages)")
    width = max((len(k) for k in s["per_topic"]), default=0)
    for topic, n in s["per_topic"].items():
        rate = s["rates_hz"].get(topic)
        print(f"  {topic.ljust(width)}  {n:7d}  {'' if rate is None else f'{rate:6.1f} Hz'}")
    err = s["mean_joint_error_rad"]
    print(
        "  controller mean joint tracking error (active):"
        f" {'n/a' if err is None else f'{err:.3f} rad'}"
    )
    z = s["min_pelvis_height_m"]
    print(
        f"  robot stayed up: {'yes' if s['stayed_up'] else 'NO'} (lowest pelvis"
        f" {'n/a' if z is None else f'{z:.2f} m'})"
    )


class Phase:
    """One phase's robot states: the first seen, and the predicate after the tail."""

    def __init__(self, states: Subscriber, scene: SimScene, task: str):
        self.states, self.scene, self.task = states, scene, task
        self.start = self._state()
        self.result: dict = {}

    def _state(self) -> RobotState:
        return self.states.latest(1.0)  # StaleError: no robot state for a second

    def judge(self) -> dict:
        before = self._state()
        time.sleep(VELOCITY_WINDOW_S)
        after = self._state()
        ok, _ = robot_success(self.scene, self.task, before, after)
        _, moved = robot_success(self.scene, self.task, self.start, after)
        z = after.base_pos_m[2] if after.base_pos_m is not None else float("nan")
        self.result = {"success": ok, "moved_m": moved, "pelvis_m": float(z)}
        return self.result


def wait_up(url: str, timeout_s: float, run_dir: str, programs: tuple[str, ...]) -> dict:
    """The status document once each of ``programs`` is up (the robot is not ok yet: the
    controller damps, sending nothing, until references come).

    Raises:
        BifrostError: not so within ``timeout_s`` [s] (the last table and the logs named).
    """
    deadline = time.monotonic() + timeout_s
    body: dict = {}
    while time.monotonic() < deadline:
        try:
            body = fetch_status(url, timeout_s=2.0)
        except BifrostError:
            body = {}
        services = body.get("services", {})
        if all(p in services and services[p]["up"] for p in programs):
            return body
        time.sleep(0.5)
    table = format_status(body) if body else "the status service never answered"
    raise BifrostError(
        f"services did not all come up within {timeout_s:.0f} s:\n{table}\nlogs:"
        f" {RunDir.at(run_dir).logs}"
    )


def in_thread(target, *args) -> tuple[threading.Thread, dict]:
    """Run ``target(*args)`` on a thread; its return value or exception lands in the dict."""
    out: dict = {}

    def body() -> None:
        try:
            out["result"] = target(*args)
        except BaseException as err:  # noqa: BLE001 - reported by the caller
            out["error"] = err

    thread = threading.Thread(target=body, name=getattr(target, "__name__", "phase"), daemon=True)
    thread.start()
    return thread, out


def _wait(done: Callable[[], bool], stop: threading.Event, url: str, label: str) -> None:
    """Wait until ``done()`` (polled every 0.1 s) or ``stop``, printing the controller's state
    every 5 s."""
    t0 = shown = time.monotonic()
    while not done() and not stop.is_set():
        stop.wait(0.1)
        if time.monotonic() - shown >= 5.0 and not done() and not stop.is_set():
            shown = time.monotonic()
            ctl = fetch_json(url, "/services/controller")
            err = ctl.get("info", {}).get("joint_error_rad")
            print(
                f"  {label} {time.monotonic() - t0:5.0f} s  controller"
                f" {ctl.get('state') or '-':8s} joint error"
                f" {'n/a' if err is None else f'{err:.3f} rad'}",
                flush=True,
            )


def _tail(stop: threading.Event, tail_s: float) -> None:
    stop.wait(tail_s)
    if stop.is_set():
        raise BifrostError("stopped")


class _StreamEnd:
    """Whether a subscriber's stream has ended: it received messages since this was made,
    and none for ``quiet_s`` [s]; ``last`` is when it received the newest [monotonic s]."""

    def __init__(self, sub: Subscriber, quiet_s: float = 1.0):
        self.sub, self.quiet_s = sub, quiet_s
        self._count, self.last = sub.received, time.monotonic()
        self._started = False

    def __call__(self) -> bool:
        now = time.monotonic()
        if self.sub.received != self._count:
            self._count, self.last, self._started = self.sub.received, now, True
        return self._started and now - self.last >= self.quiet_s


def _phase_line(name: str, r: dict) -> str:
    if not r:
        return f"{name}: not judged"
    moved = ", ".join(f"{k} {v:.2f} m" for k, v in r["moved_m"].items() if v > _MOVED_M)
    return (
        f"{name}: task {'SUCCESS' if r['success'] else 'not done'} on the robot"
        f" (objects moved: {moved or 'none'}; pelvis at {r['pelvis_m']:.2f} m)"
    )


def run_demonstrator(
    source: TaskConfig, bus: BusConfig, stop: threading.Event, duration_s: float | None = None
) -> None:
    """The demonstrator as a capture source (``source:task``) in this thread at SCHED_FIFO
    ``_INPUT_PRIORITY``, until its episode is over (``source.record``), ``duration_s`` [s]
    has passed or ``stop`` is set."""
    from services.capture.service import CaptureConfig
    from services.capture.service import run as capture

    set_rt_priority(_INPUT_PRIORITY, "demo")  # this thread, and the Zenoh threads it starts
    capture(CaptureConfig(bus=bus, source=source, duration_s=duration_s), stop)


def _replay(file: str, bus: BusConfig, stop: threading.Event):
    from services.recorder.replay import ReplayConfig, replay

    cfg = ReplayConfig(
        file=file,
        bus=bus,
        keys=(f"bifrost/{bus.robot_id}/capture/**",),  # not q_low: the live retarget makes it
        restamp=True,
        rt_priority=_INPUT_PRIORITY,
        progress=False,
    )
    return replay(cfg, stop)


def main(cfg: DemoConfig) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # the stack is stopped in order, not killed
        # Set from a thread: the handler may run inside this thread's own stop.wait(), which
        # holds the event's lock (common/lifecycle.py).
        signal.signal(sig, lambda *_: threading.Thread(target=stop.set, daemon=True).start())
    t_start = time.monotonic()
    print(
        f"starting the sim profile in the {cfg.task} world, seed {cfg.seed}"
        f" (run dir {cfg.run_dir}) ...",
        flush=True,
    )
    first = TaskDemo(cfg.task, cfg.seed, TaskConfig(task=cfg.task).layout_size).pose_at(0.0)
    bridge = {
        "retarget": retarget_args(cfg.bridge, first.keypoint_frame(0)),
        "controller": controller_args(cfg.bridge),
    }
    profile = demo_profile(cfg.task, cfg.seed, args=bridge)
    scene = SimScene(SimConfig(task=cfg.task, task_seed=cfg.seed))  # the robot's world
    run = up(profile, cfg.run_dir)
    settings = run.settings()
    robot_id = settings["ROBOT_ID"]
    url = run.status_url()
    view = f"http://{settings['VIEWER_HOST']}:{settings['VIEWER_PORT']}"
    bus_cfg = bus_from_run_dir(BusConfig(), cfg.run_dir)
    files: dict[str, list[Path]] = {}
    judged: dict[str, dict] = {}
    replayed = None
    viewer: dict = {}
    try:
        body = wait_up(url, cfg.up_timeout_s, cfg.run_dir, profile.programs)
        print(format_status(body), flush=True)
        with Bus(bus_cfg, "demo") as bus:
            states = bus.subscriber(ROBOT_STATE, newest_only=True)
            references = bus.subscriber(REFERENCE, newest_only=True)
            if not states.wait(5.0):
                raise BifrostError("no robot state within 5 s of the services being ok")
            print(f"\noperator view: {view}  (the G1, the objects, both wrist images)", flush=True)
            print(f"\n1. demonstration: the demonstrator does {cfg.task} seed {cfg.seed} ...")
            phase = Phase(states, scene, cfg.task)
            recordings = Path(settings["RECORDINGS"])
            before = set(recordings.glob("*.mcap"))
            source = TaskConfig(task=cfg.task, seed=cfg.seed, lead_in_s=LEAD_IN_S)
            thread, out = in_thread(run_demonstrator, source, bus_cfg, stop)
            # Judged tail_s after the last reference, within the controller's hold: the
            # demonstrator's thread ends only once the recorder has closed the episode,
            # which a loaded host may take seconds to do.
            ended = _StreamEnd(references)
            _wait(lambda: ended() or not thread.is_alive(), stop, url, "demonstration")
            _tail(stop, max(cfg.tail_s - (time.monotonic() - ended.last), 0.0))
            judged["demonstration"] = phase.judge()
            _wait(lambda: not thread.is_alive(), stop, url, "demonstration")
            if "error" in out:
                raise out["error"]
            files["demonstration"] = sorted(set(recordings.glob("*.mcap")) - before)
            print(
                _phase_line("  live, the G1 following the demonstrator", phase.result), flush=True
            )
            if cfg.replay and files["demonstration"]:
                recorded = str(files["demonstration"][0])
                print(
                    "\n2. replay: restarting the robot bridge, the controller and retarget ...",
                    flush=True,
                )
                rpc = run.rpc(timeout_s=30.0).supervisor
                for name in reversed(_RESTARTED):
                    rpc.stopProcess(name)
                for name in _RESTARTED:
                    rpc.startProcess(name)
                wait_up(url, cfg.up_timeout_s, cfg.run_dir, _RESTARTED)
                phase = Phase(states, scene, cfg.task)
                started = recorder_command(
                    bus.session,
                    robot_id,
                    "start",
                    task=cfg.task,
                    seed=cfg.seed,
                    operator="replay",
                    notes=f"replay of {recorded} (capture streams, re-stamped)",
                )
                print(f"  recording -> {started['file']}; replaying {recorded} ...", flush=True)
                thread, out = in_thread(_replay, recorded, bus_cfg, stop)
                _wait(lambda: not thread.is_alive(), stop, url, "replay")
                if "error" in out:
                    raise out["error"]
                replayed = out["result"]
                _tail(stop, cfg.tail_s)
                judged["replay"] = phase.judge()
                stopped = recorder_command(bus.session, robot_id, "stop")
                files["replay"] = [Path(p) for p in stopped["files"]]
                print(_phase_line("  the G1 replaying the demonstration", phase.result))
            viewer = fetch_json(url, "/services/viewer")
    except (BifrostError, StaleError) as err:
        print(f"demo failed: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    finally:
        print("\nstopping the stack ...", flush=True)
        down(cfg.run_dir)
    return _report(cfg, files, judged, replayed, viewer, view, robot_id, t_start)


def _report(cfg, files, judged, replayed, viewer, view, robot_id, t_start) -> int:
    from services.recorder.foxglove import FoxgloveConfig, export

    summaries = {name: summarize(paths, robot_id) for name, paths in files.items() if paths}
    exports: dict[str, tuple[str, dict]] = {}
    for name, paths in files.items():
        if cfg.export and paths:
            out = str(paths[0]).removesuffix(".mcap") + ".foxglove.mcap"
            res = export(
                FoxgloveConfig(input=str(paths[0]), output=out, robot_every=3, progress=False)
            )
            exports[name] = (out, res.written)
    for name, s in summaries.items():
        _print_summary(f"{name} recording", s)
    print(f"\n== {cfg.task}, seed {cfg.seed}")
    demo = summaries.get("demonstration", {}).get("demo_success", "")
    verdict = {"true": "SUCCESS", "false": "not done"}.get(demo, "n/a")
    print(f"demonstrator (its own world): {verdict}")
    print(_phase_line("demonstration, live on the G1", judged.get("demonstration", {})))
    if cfg.replay:
        if replayed is not None:
            left = ", ".join(f"{k} {v}" for k, v in replayed.skipped_by_topic.items()) or "nothing"
            print(
                f"replay: {replayed.published} messages published (capture streams, re-stamped);"
                f" left out: {left}"
            )
        print(_phase_line("replay, executed by the G1", judged.get("replay", {})))
    errors = viewer.get("errors") or {}
    print(
        f"operator view {view}: {viewer.get('info', {}).get('updates', 0)} updates,"
        f" errors {errors or 'none'}"
    )
    for name, paths in files.items():
        print(f"{name} recording: {', '.join(map(str, paths)) or 'none'}")
    for name, (out, written) in exports.items():
        print(f"foxglove export ({name}): {out}  ({written.get('/world/scene', 0)} scene updates)")
    for paths in files.values():
        for path in paths:
            print(f"replay it onto the bus with:  .venv/bin/bifrost replay {path}")
    print(f"demo took {time.monotonic() - t_start:.0f} s (load {os.getloadavg()[0]:.1f})")
    ok = (
        bool(summaries)
        and all(s["finalized"] and s["messages"] for s in summaries.values())
        and len(judged) == (2 if cfg.replay else 1)
    )
    return 0 if ok else 1


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(DemoConfig, description=__doc__)))
    except BifrostError as err:
        sys.exit(f"error: {type(err).__name__}: {err}")
