"""The simulated G1: real MuJoCo, the mjlab model, armature, floor, table, 1 kHz PD."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.errors import ConfigError
from common.g1 import ARMATURE, DEFAULT_JOINT_POS, EFFORT_LIMIT, JOINT_NAMES
from common.messages import JointCommand
from services.robot import make_robot
from services.robot.mujoco_sim import MujocoSimRobot, SimConfig, build_model


def test_model_carries_armature_floor_table_and_pd_actuators():
    m = build_model(SimConfig())
    assert m.opt.timestep == pytest.approx(0.001)
    for i, name in enumerate(JOINT_NAMES):
        assert m.dof_armature[m.jnt_dofadr[m.joint(name).id]] == pytest.approx(ARMATURE[i])
    assert m.nu == 29 + 2  # the PD actuators, then the two gripper servos
    np.testing.assert_allclose(m.actuator_forcerange[:29, 1], EFFORT_LIMIT)
    m.geom("floor")  # raises if missing
    m.geom("table_top")
    m0 = build_model(SimConfig(armature=False, table=False))
    assert all(m0.dof_armature[m0.jnt_dofadr[m0.joint(n).id]] == 0 for n in JOINT_NAMES)


def test_registry_and_errors():
    robot = make_robot(SimConfig())
    assert isinstance(robot, MujocoSimRobot) and robot.name == "mujoco"
    with pytest.raises(ConfigError, match=r"available backends: mujoco \(SimConfig\), unitree"):
        make_robot(SimConfig)  # the type, not a config
    with pytest.raises(ConfigError, match="valid modes"):
        SimConfig(mode="fast")
    with pytest.raises(ConfigError, match="not connected"):
        robot.read_state()


def test_state_and_pd_torque_is_clipped():
    with MujocoSimRobot() as robot:
        s = robot.read_state()
        np.testing.assert_allclose(s.q, DEFAULT_JOINT_POS, atol=1e-9)
        assert s.base_pos_m is not None
        assert 0.7 < s.base_pos_m[2] < 0.85 and np.isclose(np.linalg.norm(s.imu_quat), 1)
        q_des = np.array(DEFAULT_JOINT_POS) + 2.0  # far away: every torque saturates
        robot.send_command(
            JointCommand(stamp_ns=0, q_des=q_des, kp=np.full(29, 500.0), kd=np.zeros(29))
        )
        robot.advance(0.001)
        tau = robot.read_state().tau
        assert np.all(np.abs(tau) <= EFFORT_LIMIT + 1e-9)
        np.testing.assert_allclose(np.abs(tau), EFFORT_LIMIT, rtol=1e-6)
    with MujocoSimRobot(mode="realtime") as robot, pytest.raises(ConfigError, match="lockstep"):
        robot.advance(0.02)


def test_realtime_mode_paces_to_wall_clock():
    with MujocoSimRobot(mode="realtime", freeze_until_command=False) as robot:
        t0, s0 = time.perf_counter(), robot.sim_time_s
        time.sleep(0.5)
        ratio = (robot.sim_time_s - s0) / (time.perf_counter() - t0)
    assert 0.5 < ratio < 1.5  # loose: a busy CI machine may lag


def _stand(armature: bool, seconds: float) -> tuple[float, float]:
    from tracking.reference import ReferenceTarget
    from tracking.twist2 import Twist2Tracker

    tracker = Twist2Tracker()
    with MujocoSimRobot(armature=armature, table=False) as robot:
        s = robot.read_state()
        assert s.base_pos_m is not None and s.base_quat is not None
        tgt = ReferenceTarget(
            s.base_pos_m.copy(),
            np.array([1.0, 0, 0, 0]),
            np.array(DEFAULT_JOINT_POS),
            np.zeros(29),
            np.zeros(3),
            np.zeros(3),
        )
        max_dq = 0.0
        for _ in range(int(seconds * 50)):
            s = robot.read_state()
            robot.send_command(
                JointCommand(stamp_ns=0, q_des=tracker.step(s, tgt), kp=tracker.kp, kd=tracker.kd)
            )
            robot.advance(0.02)
            max_dq = max(max_dq, float(np.abs(s.dq).max()))
        end = robot.read_state().base_pos_m
        assert end is not None
        return float(end[2]), max_dq


def test_armature_stops_pd_chatter():
    """Measured: with armature TWIST2 stands quietly; without, the 1 kHz PD chatters
    (joint speeds above 50 rad/s on the wrists/ankles) — on walks it also falls."""
    z_arm, dq_arm = _stand(True, 4.0)
    z_no, dq_no = _stand(False, 4.0)
    assert z_arm > 0.7 and dq_arm < 10.0
    assert dq_no > 5 * dq_arm


def _tilt_cos(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(w * w - x * x - y * y + z * z)  # R[2, 2]: cos of the pelvis tilt


@pytest.mark.parametrize("gantry", [False, True])
def test_gantry_rope_holds_a_damped_robot_and_is_slack_while_it_stands(gantry):
    robot = MujocoSimRobot(SimConfig(mode="lockstep", table=False, gantry=gantry))
    with robot:
        start = robot.read_state().base_pos_m
        assert start is not None and robot.model is not None and robot.data is not None
        z0 = float(start[2])
        if gantry:  # standing in the initial pose, the rope is slack
            rope = robot.model.tendon("gantry_rope").id
            assert robot.data.ten_length[rope] < robot.model.tendon_range[rope][1] - 0.05
        q = robot.read_state().q
        robot.send_command(
            JointCommand(stamp_ns=1, q_des=q, kp=np.zeros(29), kd=np.full(29, 2.0))
        )  # damping
        robot.advance(3.0)
        s = robot.read_state()
    assert s.base_pos_m is not None and s.base_quat is not None
    if gantry:
        assert z0 - 0.1 - 0.02 < s.base_pos_m[2] < z0 - 0.05 and _tilt_cos(s.base_quat) > 0.95
    else:
        assert s.base_pos_m[2] < 0.3


def test_gantry_slack_must_be_positive():
    with pytest.raises(ConfigError, match="gantry_slack_m"):
        SimConfig(gantry=True, gantry_slack_m=0.0)
