"""The robot's simulated wrist cameras render the simulator's world: its grippers and objects.

Real MuJoCo: a lockstep G1 with grippers in the pick_place task, its states rendered by
the cameras' scene (built from the same SimConfig), and both over a real Zenoh bus.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from benchmarks.harness import running, wait_until
from common.bus import Bus
from common.errors import ConfigError
from common.topics import ROBOT_CAMERA, ROBOT_STATE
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
    cameras_cfg = CamerasConfig(bus=bus_config, scene=SceneConfig(sim=SIM))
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
