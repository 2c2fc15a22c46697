"""The UMI grippers on the simulated G1's wrists: TCP frame, mass, actuation.

TWIST2 standing, walking, crouching and reaching with them: tests/test_sim.py and
tests/test_controller_skr.py (the grippers are on by default).
"""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from common.g1 import DEFAULT_JOINT_POS, NUM_JOINTS, Keypoint
from common.kinematics import random_stance
from common.messages import JointCommand
from services.retarget.skr import SkrRetargeter
from services.robot.mujoco_sim import MujocoSimRobot
from world.g1_sim import SimConfig, build_model
from world.mount import RUBBER_HAND_MASS_KG


@pytest.fixture(scope="module")
def skr_kin():
    return SkrRetargeter().kin


def test_skr_tcp_is_the_fingertip_midpoint(skr_kin):
    """SKR's TCP keypoint (Pinocchio, no gripper in its model) lands between the fingertips
    of the gripper MuJoCo simulates, with the gripper's orientation, in any configuration."""
    import mujoco

    from world.gripper import Gripper

    m = build_model(SimConfig(grippers=True))
    d = mujoco.MjData(m)
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in skr_kin.model.names[2:]])
    grippers = {"left": Gripper(m, "left"), "right": Gripper(m, "right")}
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = random_stance(skr_kin, rng)
        d.qpos[0:7] = q[0:7]
        d.qpos[qadr] = q[7:]
        for g in grippers.values():
            g.set_width(d, rng.uniform(0.0, 0.09))
        mujoco.mj_kinematics(m, d)
        poses = skr_kin.keypoint_poses(q, (Keypoint.LEFT_TCP, Keypoint.RIGHT_TCP))
        for pose, (side, g) in zip(poses, grippers.items(), strict=True):
            np.testing.assert_allclose(g.fingertip_midpoint_m(d), pose[:3, 3], atol=1e-6)
            rot = d.xmat[m.body(f"{side}_gripper").id].reshape(3, 3)
            np.testing.assert_allclose(rot, pose[:3, :3], atol=1e-6)


def test_grippers_replace_the_rubber_hands():
    m = build_model(SimConfig(grippers=True))
    names = [m.geom(i).name for i in range(m.ngeom)]
    meshes = [m.mesh(m.geom_dataid[i]).name for i in range(m.ngeom) if m.geom_dataid[i] >= 0]
    assert not any("hand_collision" in n for n in names)
    assert not any("rubber_hand" in n for n in meshes)
    assert m.nu == NUM_JOINTS + 2 and m.actuator(NUM_JOINTS).name == "left_gripper"
    assert build_model(SimConfig(grippers=False)).nu == NUM_JOINTS  # the rubber hands


def test_grippers_replace_the_rubber_hands_mass():
    """Each hand's end of the arm (the wrist yaw link's subtree) weighs the rubber hand's less
    the hand plus the gripper; the bare link's centre of mass sits inside the link."""
    rubber, grip = (build_model(SimConfig(grippers=g)) for g in (False, True))
    for side in ("left", "right"):
        gripper = sum(
            grip.body_mass[b]
            for b in range(grip.nbody)
            if grip.body(b).name.startswith((f"{side}_gripper", f"{side}_finger"))
        )
        link = f"{side}_wrist_yaw_link"
        assert grip.body(link).subtreemass[0] == pytest.approx(
            rubber.body(link).subtreemass[0] - RUBBER_HAND_MASS_KG + gripper
        )
        assert grip.body(link).mass[0] == pytest.approx(
            rubber.body(link).mass[0] - RUBBER_HAND_MASS_KG
        )
        # the bare link's centre of mass lies between the joint and the gripper's TCP
        tcp_x = grip.body(f"{side}_gripper").pos[0]
        assert 0 < grip.body(link).ipos[0] < rubber.body(link).ipos[0] < tcp_x


def test_gripper_commands_move_the_fingers_and_joint_commands_leave_them_alone():
    with MujocoSimRobot(SimConfig(grippers=True, table=False)) as robot:
        np.testing.assert_allclose(robot.gripper_widths_m(), [0.09, 0.09], atol=1e-9)  # open
        model = robot.model
        assert model is not None  # connected by the with
        kp = model.actuator_gainprm[NUM_JOINTS:, 0].copy()
        robot.send_command(
            JointCommand(
                stamp_ns=0, q_des=np.array(DEFAULT_JOINT_POS), kp=np.full(29, 80.0), kd=np.ones(29)
            )
        )
        np.testing.assert_array_equal(model.actuator_gainprm[NUM_JOINTS:, 0], kp)
        robot.command_grippers(np.array([0.02, 0.06]))
        robot.advance(0.5)
        np.testing.assert_allclose(robot.gripper_widths_m(), [0.02, 0.06], atol=1e-3)
        assert robot.read_state().tau.shape == (NUM_JOINTS,)
        with pytest.raises(ValueError):
            robot.command_grippers(np.array([0.02]))
    with (
        MujocoSimRobot(SimConfig(table=False, grippers=False)) as robot,
        pytest.raises(ConfigError, match="no grippers"),
    ):
        robot.command_grippers(np.zeros(2))
