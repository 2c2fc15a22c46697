"""``make demo``'s parts: its profile, the robot's task predicate, and the re-stamped replay
that lets a recorded demonstration drive the live stack through its gate."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import tyro

from bifrost_cli.profiles import program_argv
from common.bus import Bus
from common.errors import ConfigError, StaleStampError
from common.messages import GripperState, KeypointFrame, RobotState, encode, now_ns
from common.topics import GRIPPER, KEYPOINTS
from deploy.demo import demo_profile, robot_success
from services.capture.demonstrator import Demonstrator
from services.capture.viewer import ViewerConfig
from services.recorder.mcap_file import McapFile
from services.recorder.replay import ReplayConfig, replay
from services.retarget.gate import GateConfig, KeypointGate
from services.robot.service import RobotServiceConfig
from tests.samples import robot_state
from world.g1_sim import SimConfig, SimScene
from world.tasks import make_task


def test_demo_profile_puts_the_robot_and_the_view_in_the_task_world():
    profile = demo_profile("pick_place", 4)
    values = profile.resolved({"ROOT": "/r", "PYTHON": "python", "RUN_DIR": "/r/run"})
    robot = tyro.cli(RobotServiceConfig, args=program_argv(profile, "robot", values))
    view = tyro.cli(ViewerConfig, args=program_argv(profile, "viewer", values))
    assert isinstance(robot.robot, SimConfig)
    assert (robot.robot.task, robot.robot.task_seed, robot.robot.mode) == (
        "pick_place",
        4,
        "realtime",
    )
    assert (view.sim.task, view.sim.task_seed, view.cameras) == ("pick_place", 4, "capture")
    assert "capture" not in profile.programs  # the demo runs the demonstrator itself
    assert "capture" not in program_argv(profile, "status", values)


def _state(qpos: np.ndarray, stamp_ns: int) -> RobotState:
    return robot_state(stamp_ns, sim_qpos=qpos.copy())


def test_robot_success_is_the_predicate_on_the_robots_world():
    seed = 2
    scene = SimScene(SimConfig(task="pick_place", task_seed=seed))
    m = scene.model
    adr = int(m.jnt_qposadr[m.body("bread").jntadr[0]])
    start = scene.model.qpos0.copy()
    plate = make_task("pick_place").sample(seed).placement("plate").pos_m
    on_plate = start.copy()  # the bread lying on the plate (1 mm into it: in contact)
    on_plate[adr : adr + 3] = (plate[0], plate[1], plate[2] + 0.008 + 0.03 - 0.001)
    sliding = on_plate.copy()
    sliding[adr] -= 0.02  # 2 cm in 0.1 s before: 0.2 m/s, not at rest
    t = 10**18

    ok, moved = robot_success(scene, "pick_place", _state(start, t), _state(start, t + 10**8))
    assert not ok and max(moved.values()) == 0.0
    ok, moved = robot_success(scene, "pick_place", _state(on_plate, t), _state(on_plate, t + 10**8))
    assert ok and moved["bread"] == 0.0
    ok, _ = robot_success(scene, "pick_place", _state(sliding, t), _state(on_plate, t + 10**8))
    assert not ok
    _, moved = robot_success(scene, "pick_place", _state(start, t), _state(on_plate, t + 10**8))
    assert moved["bread"] == pytest.approx(
        np.linalg.norm(on_plate[adr : adr + 3] - start[adr : adr + 3])
    )
    assert moved["apple"] == 0.0
    with pytest.raises(ConfigError, match="sim_qpos"):
        robot_success(scene, "pick_place", _state(start[:-1], t), _state(start, t + 10**8))
    with pytest.raises(ConfigError, match="later one"):
        robot_success(scene, "pick_place", _state(start, t), _state(start, t))


def _old_demonstration(path, robot_id: str, n: int = 45) -> list[int]:
    """A recording made ten minutes ago: n K5 frames of the scripted human at 90 Hz (each
    received 5 ms after its stamp) and a gripper state with each; returns the frames' stamps."""
    f = McapFile(path)
    kp = f.channel(KEYPOINTS.key(robot_id), KeypointFrame.SCHEMA)
    grip = f.channel(GRIPPER.key(robot_id), GripperState.SCHEMA)
    demo = Demonstrator(5)
    t0 = now_ns() - 600 * 10**9
    stamps = []
    for i in range(n):
        stamp = t0 + i * 11_111_111
        pose = demo.pose_at(1.0 + i / 90)
        frame = KeypointFrame(
            stamp_ns=stamp, pos_m=pose.pos_m, quat=pose.quat, valid=np.ones(5, bool)
        )
        widths = GripperState(stamp_ns=stamp + 1000, width_m=pose.grip_m, valid=np.ones(2, bool))
        for cid, msg in ((kp, frame), (grip, widths)):
            data = encode(msg, seq=i, source="capture")
            f.write(cid, data, log_time_ns=stamp + 5_000_000, publish_time_ns=stamp, sequence=i)
        stamps.append(stamp)
    f.close()
    return stamps


@pytest.mark.parametrize("restamp", [False, True])
def test_a_restamped_replay_passes_the_live_gate_as_a_new_demonstration(
    bus_config, tmp_path, restamp
):
    """Replayed onto a bus, a ten-minute-old demonstration's keypoints go through the retarget
    service's gate at receipt: stale as recorded, accepted once re-stamped, with the recorded
    spacing and the gripper widths shifted by the same offset."""
    path = tmp_path / "old.mcap"
    recorded = _old_demonstration(path, bus_config.robot_id)
    gate = KeypointGate(GateConfig(), 5)
    verdicts: list[str] = []
    stamps: list[int] = []
    grip_stamps: list[int] = []
    lock = threading.Lock()

    def on_frame(frame: KeypointFrame) -> None:
        with lock:
            stamps.append(frame.stamp_ns)
            try:
                gate.check(frame, now_ns())
                verdicts.append("accepted")
            except StaleStampError:
                verdicts.append("stale")

    with Bus(bus_config, "watcher") as bus:
        bus.subscriber(KEYPOINTS, callback=on_frame, newest_only=False)
        bus.subscriber(
            GRIPPER, callback=lambda g: grip_stamps.append(g.stamp_ns), newest_only=False
        )
        time.sleep(0.3)  # the subscriptions reach the router
        result = replay(
            ReplayConfig(file=str(path), bus=bus_config, restamp=restamp, progress=False)
        )
        deadline = time.monotonic() + 5
        while len(verdicts) < len(recorded) and time.monotonic() < deadline:
            time.sleep(0.01)
    assert result.published == 2 * len(recorded)
    if not restamp:
        assert verdicts == ["stale"] * len(recorded) and stamps == recorded
        return
    assert verdicts == ["accepted"] * len(recorded)
    shift = stamps[0] - recorded[0]
    assert shift > 599 * 10**9  # ten minutes later
    assert [s - shift for s in stamps] == recorded
    assert [g - shift for g in grip_stamps] == [s + 1000 for s in recorded]


def test_restamp_is_for_capture_streams_only(tmp_path):
    path = tmp_path / "old.mcap"
    _old_demonstration(path, "test", n=2)
    with pytest.raises(ConfigError, match="restamp applies to the capture streams only"):
        ReplayConfig(file=str(path), control=True, restamp=True)
