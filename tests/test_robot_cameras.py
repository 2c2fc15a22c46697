"""The robot's wrist cameras: the simulated ones render the simulator's world (its grippers
and objects); the real ones (OpenCV devices, here video files) publish the same messages.

Real MuJoCo: a lockstep G1 with grippers in the pick_place task, its states rendered by
the cameras' scene (built from the same SimConfig), and both over a real Zenoh bus.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from benchmarks.harness import running, wait_until
from common.bus import Bus
from common.errors import ConfigError, DeviceError
from common.messages import CameraFrame, Heartbeat, now_ns
from common.topics import HEARTBEAT, ROBOT_CAMERA, ROBOT_STATE
from common.wrist_camera import SIDES, CameraConfig, jpeg_frame, square_resize
from services.robot.cameras import CamerasConfig, SceneConfig, WristCameraScene
from services.robot.cameras import run as run_cameras
from services.robot.mujoco_sim import MujocoSimRobot
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot
from world.g1_sim import SimConfig

SIM = SimConfig(task="pick_place", task_seed=3)


@pytest.fixture(scope="module")
def scene():
    s = WristCameraScene(SceneConfig(sim=SIM))
    yield s
    s.close()


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels that differ by more than JPEG-like noise."""
    return float(np.mean(np.abs(a.astype(int) - b).max(axis=-1) > 30))


def test_views_follow_the_objects_and_fingers_of_the_physics_state(scene):
    with MujocoSimRobot(SIM) as robot:
        state = robot.read_state()
        scene.set_state(state)
        left, right = scene.render("left"), scene.render("right")
        assert left.shape == right.shape == (224, 224, 3) and left.dtype == np.uint8
        assert left.std() > 10 and not np.array_equal(left, right)
        # The bread, put 0.25 m in front of the right camera: only the right view changes.
        m, d = robot.model, robot.data
        assert m is not None and d is not None
        cam = m.camera("right_wrist").id
        ahead = d.cam_xpos[cam] - 0.25 * d.cam_xmat[cam].reshape(3, 3)[:, 2]
        adr = m.jnt_qposadr[m.joint("bread_joint").id]
        qpos = np.array(state.sim_qpos)
        qpos[adr : adr + 3] = ahead
        scene.set_state(dataclasses.replace(state, sim_qpos=qpos))
        assert _changed(scene.render("right"), right) > 0.005  # the loaf, ~25 px across
        assert np.array_equal(scene.render("left"), left)
        # Closing the right fingers shows in the right view (the camera sees its own gripper).
        robot.command_grippers(np.array([0.09, 0.0]))
        robot.advance(0.5)
        closed = robot.read_state()
        assert closed.gripper_width_m is not None and closed.gripper_width_m[1] < 0.01
        scene.set_state(closed)
        assert _changed(scene.render("right"), right) > 0.005


def test_states_of_another_model_or_without_sim_qpos_are_refused(scene):
    with MujocoSimRobot(SimConfig(table=False)) as robot:  # another world: another qpos size
        state = robot.read_state()
    with pytest.raises(ConfigError, match="simulator settings"):
        scene.set_state(state)
    with pytest.raises(ConfigError, match="no sim_qpos"):
        scene.set_state(dataclasses.replace(state, sim_qpos=None))
    with pytest.raises(ConfigError, match="sim.grippers"):
        SceneConfig(sim=SimConfig(grippers=False))


def test_cameras_publish_the_bridges_world_on_its_state_stamps(bus_config):
    robot_cfg = RobotServiceConfig(bus=bus_config, robot=dataclasses.replace(SIM, mode="realtime"))
    cameras_cfg = CamerasConfig(bus=bus_config, camera=SceneConfig(sim=SIM))
    with (
        running(robot=(run_robot, robot_cfg), cameras=(run_cameras, cameras_cfg)) as out,
        Bus(bus_config, "policy") as bus,
    ):
        stamps: list[int] = []
        bus.subscriber(ROBOT_STATE, callback=lambda s: stamps.append(s.stamp_ns))
        frames = {side: [] for side in ("left", "right")}
        for side, got in frames.items():
            bus.subscriber(ROBOT_CAMERA, callback=got.append, side=side)
        wait_until(lambda: min(len(f) for f in frames.values()) >= 3, 20)
    left = {f.stamp_ns for f in frames["left"]}
    assert len(left) >= 3 and left == {f.stamp_ns for f in frames["right"]}
    assert left <= set(stamps)  # each pair shows one published robot state
    assert "ConfigError" not in out["cameras"]["errors"], out["cameras"]  # each state fit the scene


def _write_video(path, colour: tuple[int, int, int], frames: int = 12) -> np.ndarray:
    """A 320x240 MJPG file: a ``colour`` centre, red and blue 40 px side bands (outside the
    centre square, so the crop removes them); returns the frame."""
    import cv2

    frame = np.full((240, 320, 3), colour, np.uint8)
    frame[:, :40] = (0, 0, 255)
    frame[:, 280:] = (255, 0, 0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, (320, 240))
    for _ in range(frames):
        writer.write(frame)
    writer.release()
    return frame


def _collect(bus: Bus, frames: dict, n: int, timeout_s: float) -> None:
    for side, got in frames.items():
        bus.subscriber(
            ROBOT_CAMERA, callback=lambda f, got=got: got.append((now_ns(), f)), side=side
        )
    wait_until(lambda: min(len(f) for f in frames.values()) >= n, timeout_s)


def test_a_rendered_view_becomes_a_jpeg_frame_that_decodes_to_the_same_colours():
    """:func:`jpeg_frame` takes a render's RGB and writes JPEG's BGR: the frame decodes as
    the policy service decodes it to the same image, red where it was red; its size and
    stamp are the view's."""
    from services.policy.dataset import decode_image

    rgb = np.zeros((48, 48, 3), np.uint8)
    rgb[:, :24] = (220, 20, 20)  # red left half
    rgb[:, 24:] = (20, 20, 220)  # blue right half
    frame = jpeg_frame(rgb, "left", 123, 95)
    assert (frame.side, frame.stamp_ns, frame.width, frame.height) == ("left", 123, 48, 48)
    assert frame.encoding == "jpeg"
    assert np.abs(decode_image(frame, 48).astype(int) - rgb.astype(int)).mean() < 4


def test_real_cameras_publish_what_the_sim_cameras_publish(bus_config, tmp_path):
    """``camera:opencv`` against video files and ``camera:sim`` against robot states, side by
    side on one router: the same message on the same keys, of the same size; the real image is
    the centre square of the frame; its stamp is the grab time less the calibrated latency."""
    import cv2

    latency_s = 0.05
    sources = {
        "left": _write_video(tmp_path / "left.avi", (60, 120, 180)),
        "right": _write_video(tmp_path / "right.avi", (180, 120, 60)),
    }
    real_bus = dataclasses.replace(bus_config, robot_id="real")
    real_cfg = CamerasConfig(
        bus=real_bus,
        camera=CameraConfig(
            left=str(tmp_path / "left.avi"),
            right=str(tmp_path / "right.avi"),
            latency_s=latency_s,
            file_fps=30,
        ),
    )
    sim_cfg = CamerasConfig(bus=bus_config, camera=SceneConfig(sim=SIM))
    with MujocoSimRobot(SIM) as robot:
        state = robot.read_state()
    sim_frames: dict[str, list] = {side: [] for side in SIDES}
    real_frames: dict[str, list] = {side: [] for side in SIDES}
    stamps: list[int] = []
    stop = threading.Event()
    with Bus(bus_config, "robot") as bus, Bus(real_bus, "policy") as real:
        pub = bus.publisher(ROBOT_STATE)

        def feed() -> None:  # fresh robot states for the sim cameras
            while not stop.is_set():
                s = dataclasses.replace(state, stamp_ns=now_ns())
                stamps.append(s.stamp_ns)
                pub.put(s)
                stop.wait(0.02)

        feeder = threading.Thread(target=feed)
        feeder.start()
        try:
            with running(real=(run_cameras, real_cfg), sim=(run_cameras, sim_cfg)) as out:
                _collect(real, real_frames, 5, 20)
                _collect(bus, sim_frames, 3, 30)
        finally:
            stop.set()
            feeder.join(5)
    assert min(len(f) for f in real_frames.values()) >= 5, out.get("real")
    assert min(len(f) for f in sim_frames.values()) >= 3, out.get("sim")
    for side in SIDES:
        sim_msg, real_msg = sim_frames[side][-1][1], real_frames[side][-1][1]
        assert type(sim_msg) is type(real_msg) is CameraFrame
        same = ("side", "encoding", "width", "height")
        assert [getattr(real_msg, k) for k in same] == [getattr(sim_msg, k) for k in same]
        assert real_msg.side == side and real_msg.encoding == "jpeg"
        sim_img, real_img = (
            cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
            for m in (sim_msg, real_msg)
        )
        assert sim_img is not None and real_img is not None
        images = [sim_img, real_img]
        assert images[0].shape == images[1].shape == (sim_msg.height, sim_msg.width, 3)
        # The crop: the centre square of the 320x240 frame, resized (no side bands).
        want = square_resize(sources[side], real_msg.width).astype(int)
        assert np.abs(images[1].astype(int) - want).mean() < 8
        # Stamps: the sim's are the robot states' own; the real ones the grab less the latency.
        assert all(f.stamp_ns in set(stamps) for _, f in sim_frames[side])
        assert all(f.stamp_ns <= t - latency_s * 1e9 for t, f in real_frames[side])
    assert out["real"]["errors"] == {} and out["real"]["left_frames"] >= 5, out["real"]


def test_a_missing_real_camera_is_a_device_error_and_publishes_nothing(bus_config, tmp_path):
    _write_video(tmp_path / "left.avi", (90, 90, 90))
    cfg = CamerasConfig(
        bus=bus_config,
        camera=CameraConfig(left=str(tmp_path / "left.avi"), right=str(tmp_path / "gone.avi")),
    )
    frames: list = []
    beats: list[Heartbeat] = []
    with Bus(bus_config, "policy") as bus:
        for side in SIDES:
            bus.subscriber(ROBOT_CAMERA, callback=frames.append, side=side)
        bus.subscriber(HEARTBEAT, callback=beats.append, service="cameras")
        time.sleep(0.3)  # the subscriptions reach the router
        with pytest.raises(DeviceError, match="right camera .*gone.avi.* cannot be opened"):
            run_cameras(cfg, threading.Event())
        wait_until(lambda: beats, 5)
    assert frames == []
    assert beats and beats[-1].state == "no device" and "gone.avi" in beats[-1].last_error
    assert beats[-1].errors == {"DeviceError": 1}


def test_the_robots_wrist_cameras_see_what_the_demonstrators_see():
    """The policy learns from the demonstrator's wrist images and acts on the robot's: with
    the free grippers of the demonstrator's world put where the robot's mounted ones are
    (same task instance, same jaw widths), both worlds render the same views (same
    lighting, same near plane: no dark arc of the palm's edge in one only)."""
    import mujoco

    from services.capture.task import TaskDemo
    from world.camera import WristCamera
    from world.fisheye import FisheyeLens
    from world.gripper import Gripper

    demo = TaskDemo(SIM.task, SIM.task_seed, 5)
    with MujocoSimRobot(SIM) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None
        mujoco.mj_forward(m, d)
        for side in SIDES:
            body = m.body(f"{side}_gripper").id
            g = Gripper(demo.model, side)
            g.place(demo.data, d.xpos[body].copy(), d.xquat[body].copy())
            g.set_width(demo.data, Gripper(m, side).width_m(d))
        mujoco.mj_forward(demo.model, demo.data)
        lens = FisheyeLens(size_px=64)
        cams = WristCamera(m, lens), WristCamera(demo.model, lens)
        try:
            for side in SIDES:
                robot_view, demo_view = cams[0].render(d, side), cams[1].render(demo.data, side)
                assert _changed(robot_view, demo_view) < 0.02, side
                diff = np.abs(robot_view.astype(int) - demo_view).mean()
                assert diff < 2.0, (side, diff)
        finally:
            for c in cams:
                c.close()
