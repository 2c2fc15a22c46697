"""The Unitree backend's grippers: goal widths to emulated servos on ptys (the real SDKs),
measured widths back in RobotState, against the fake G1 on DDS loopback."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import StaleError
from tests.servo_emulator import ServoEmulator
from tests.test_gripper_driver import CLOSED, calibrated, per_tick, wait_for
from tests.test_unitree_bridge import dds_env, fake_robot  # noqa: F401 - the fake G1 fixtures


def fresh_state(robot):
    """The newest RobotState, None while the fake G1's LowState is late (a loaded machine)."""
    try:
        return robot.read_state()
    except StaleError:
        return None


def widths(robot) -> np.ndarray:
    """The measured widths, NaN while there are none (or no fresh state)."""
    state = fresh_state(robot)
    w = None if state is None else state.gripper_width_m
    return np.full(2, np.nan) if w is None else w


def test_unitree_grippers_follow_goals_and_report_widths(fake_robot, tmp_path):  # noqa: F811
    from services.robot.unitree import GripperDriverError, UnitreeConfig, UnitreeRobot

    left = ServoEmulator("dynamixel", servo_id=7, model=1060)
    right = ServoEmulator("sts", servo_id=7, model=1061)
    try:
        for em, name in ((left, "l"), (right, "r")):
            calibrated(em, tmp_path / f"{name}.json")
        cfg = UnitreeConfig(
            domain_id=fake_robot.domain,
            release_wait_s=0.05,
            left_gripper=str(tmp_path / "l.json"),
            right_gripper=str(tmp_path / "r.json"),
            gripper_max_age_s=2.0,  # a loaded test machine may starve the gripper thread
        )
        with UnitreeRobot(cfg) as robot:
            assert wait_for(lambda: np.isfinite(widths(robot)).all())
            goal = np.array([0.01, 0.02])
            robot.command_grippers(goal)
            want = CLOSED + np.round(goal / per_tick())
            assert wait_for(lambda: (left.goal, right.goal) == tuple(want))
            assert left.torque and right.torque
            measured = (want - CLOSED) * per_tick()
            assert wait_for(lambda: np.allclose(widths(robot), measured))
            right.set_silent(True)  # a silent servo: no width reported, goals refused
            assert wait_for(lambda: np.isnan(widths(robot)).all())
            with pytest.raises(GripperDriverError, match=r"\['right'\] not valid"):
                robot.command_grippers(goal)
            assert robot.stats()["gripper_errors"]["GripperSilentError"] > 0
        assert not left.torque  # disconnect releases the torque the goals enabled
    finally:
        left.close()
        right.close()


def test_unitree_without_grippers_says_so(fake_robot):  # noqa: F811
    from services.robot.unitree import GripperDriverError, UnitreeConfig, UnitreeRobot

    with UnitreeRobot(UnitreeConfig(domain_id=fake_robot.domain, release_wait_s=0.05)) as robot:
        assert wait_for(
            lambda: (st := fresh_state(robot)) is not None and st.gripper_width_m is None
        )
        with pytest.raises(GripperDriverError, match="set left_gripper and right_gripper"):
            robot.command_grippers(np.array([0.01, 0.02]))


def test_a_missing_gripper_fails_connect_before_the_motion_service_is_released(
    fake_robot,  # noqa: F811
    tmp_path,
):
    from common.gripper_driver import GripperCalibration, GripperPortError
    from services.robot.unitree import UnitreeConfig, UnitreeRobot

    gone = GripperCalibration("dynamixel", "/dev/ttyUSB_gone", 57600, 1, 1060, 1000, 2600, 0.03)
    gone.save(tmp_path / "gone.json")
    cfg = UnitreeConfig(
        domain_id=fake_robot.domain,
        release_wait_s=0.05,
        left_gripper=str(tmp_path / "gone.json"),
        right_gripper="sim",
    )
    with pytest.raises(GripperPortError, match="/dev/ttyUSB_gone"):
        UnitreeRobot(cfg).connect()
    snap = fake_robot.snapshot()
    assert snap["checks"] == 0 and snap["releases"] == 0  # the G1's own controller still runs
