"""Arm task-space correction on the real MuJoCo G1 (lockstep) with Pinocchio: the hands get
closer to the reference's world TCPs, a state without a base pose falls back to the
tracker's arms, the tracker sees the solved arms as its reference's, damping still damps."""

from __future__ import annotations

import dataclasses

import numpy as np

from common.g1 import Keypoint
from common.kinematics import G1Kinematics
from services.capture.synthetic import motion
from services.controller import ControllerConfig
from services.controller.loop import ControllerCore, run_lockstep
from services.controller.safety import Mode
from services.robot.mujoco_sim import MujocoSimRobot
from tracking.arm_correction import ARM_INDICES, ArmCorrectionConfig, ArmCorrector
from tracking.reference import ReferenceWindow
from tracking.twist2 import TWIST2_KD, TWIST2_KP

_ARMS = list(ARM_INDICES[0] + ARM_INDICES[1])
_TCPS = (Keypoint.LEFT_TCP, Keypoint.RIGHT_TCP)


def _reference(t: float):
    """Standing with the arms at rest: TWIST2 alone leaves each hand centimetres off."""
    return motion("stand").at(t, stamp_ns=int(1e9 + t * 1e9), seq=int(round(t * 50)))


def _tcp_error_m(kin: G1Kinematics, state, ref) -> np.ndarray:
    want = kin.keypoint_poses(
        kin.configuration(ref.joint_pos, ref.root_pos_m, ref.root_quat), _TCPS
    )
    got = kin.keypoint_poses(kin.configuration(state.q, state.base_pos_m, state.base_quat), _TCPS)
    return np.linalg.norm(want[:, :3, 3] - got[:, :3, 3], axis=1)


def _run(kin: G1Kinematics, on: bool) -> tuple[np.ndarray, np.ndarray]:
    """Mean TCP errors (left, right) [m] of 1 s standing after the start, and the arm kp sent."""
    cfg = ControllerConfig(arm=ArmCorrectionConfig(enabled=on))
    core = ControllerCore(cfg)
    errors: list[np.ndarray] = []
    kps: list[np.ndarray] = []
    with MujocoSimRobot() as robot:

        def on_tick(k, cmd, info) -> None:
            t = (k + 1) * cfg.dt_s
            if t >= 4.0:  # after the start (2 s blend) has settled
                errors.append(_tcp_error_m(kin, robot.read_state(), _reference(t)))
                assert cmd is not None and info.mode is Mode.ACTIVE
                kps.append(cmd.kp[_ARMS])

        r = run_lockstep(robot, _reference, 5.0, cfg, core=core, on_tick=on_tick)
        assert not r.fell
        # The e-stop damps exactly as without the correction: kp 0, kd damping_kd.
        core.safety.estop("test")
        cmd, info = core.tick(robot.read_state(), stamp_ns=int(1e9 + 5.0 * 1e9))
        assert cmd is not None and info.mode is Mode.DAMPING
        np.testing.assert_array_equal(cmd.kp, 0.0)
        np.testing.assert_array_equal(cmd.kd, cfg.safety.damping_kd)
    assert (core.arm is not None) == on and (core.arm is None or core.arm.skipped == 0)
    return np.mean(errors, axis=0), np.array(kps)


def test_arm_correction_brings_the_tcps_to_the_reference_lockstep():
    kin = G1Kinematics()
    err_off, kp_off = _run(kin, False)
    err_on, kp_on = _run(kin, True)
    # Each hand measurably closer to where the reference puts it in the world.
    assert np.all(err_on < 0.5 * err_off), (err_on, err_off)
    np.testing.assert_array_equal(kp_off, np.broadcast_to(TWIST2_KP[_ARMS], kp_off.shape))
    np.testing.assert_array_equal(kp_on, np.broadcast_to(2 * TWIST2_KP[_ARMS], kp_on.shape))


def test_arm_correction_falls_back_without_a_base_pose():
    corrector = ArmCorrector(ArmCorrectionConfig(enabled=True))
    window = ReferenceWindow()
    window.push(_reference(0.0))
    target = window.target()
    assert target is not None
    with MujocoSimRobot() as robot:
        state = robot.read_state()
    for bad in (
        dataclasses.replace(state, base_pos_m=None),
        dataclasses.replace(state, base_quat=None),
    ):
        assert corrector.plan(bad, target) is None  # the tracker's arms and gains stand
    assert corrector.skipped == 2
    assert state.base_pos_m is not None  # the simulator has the true base pose
    far = dataclasses.replace(state, base_pos_m=state.base_pos_m + [0.4, 0.0, 0.0])
    for st, w in ((state, 0.0), (far, 1.0)):  # a walking reference; a base 0.4 m off
        assert corrector.plan(st, target, weight=w) is None
    plan = corrector.plan(state, target)
    assert plan is not None and plan.weight == 1.0
    assert corrector.skipped == 2 and corrector.last_error_m < 0.01
    # The tracker is handed the solved arms as its reference's; legs and waist untouched.
    legs_waist = [i for i in range(29) if i not in _ARMS]
    seen = corrector.reference(target, plan)
    np.testing.assert_array_equal(seen.joint_pos[_ARMS], plan.arm_pos)
    np.testing.assert_array_equal(seen.joint_pos[legs_waist], target.joint_pos[legs_waist])
    np.testing.assert_array_equal(seen.root_pos_m, target.root_pos_m)
    q_track = np.asarray(target.joint_pos) + 0.1
    q, kp, kd = corrector.apply(q_track, TWIST2_KP, TWIST2_KD, plan)
    np.testing.assert_array_equal(q[legs_waist], q_track[legs_waist])
    assert not np.allclose(q[_ARMS], q_track[_ARMS])
    np.testing.assert_array_equal(kp[legs_waist], TWIST2_KP[legs_waist])
    np.testing.assert_array_equal(kd[_ARMS], 2 * TWIST2_KD[_ARMS])
    # Half the weight: half way from the tracker's arms to the solution, gains 1.5x.
    half = dataclasses.replace(plan, weight=0.5)
    q_half, kp_half, _ = corrector.apply(q_track, TWIST2_KP, TWIST2_KD, half)
    goal = plan.arm_pos + plan.sag / (1.5 * TWIST2_KP[_ARMS])
    np.testing.assert_allclose(q_half[_ARMS], q_track[_ARMS] + 0.5 * (goal - q_track[_ARMS]))
    np.testing.assert_allclose(kp_half[_ARMS], 1.5 * TWIST2_KP[_ARMS])
