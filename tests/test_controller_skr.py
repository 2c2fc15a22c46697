"""Acceptance 1 in lockstep: scripted human keypoints → SKR → TWIST2 → the MuJoCo G1.

The bus-in-the-loop version (separate processes, the real retarget service) is
``benchmarks/controller_tracking.py``; this is the short one: the same references, the
controller and the sim stepping together.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.errors import ConfigError
from common.messages import RobotState
from services.capture.human_motions import HumanMotion
from services.controller import ControllerConfig, DriftConfig
from services.controller.loop import DriftCorrector, correct_drift, run_lockstep
from services.retarget.offline import SkrTrack
from services.robot.mujoco_sim import MujocoSimRobot
from tracking.reference import ReferenceTarget, yaw_from_quat


@pytest.fixture(scope="module")
def tour() -> SkrTrack:
    return SkrTrack(HumanMotion("tour").frames())


def test_human_motions_through_skr(tour):
    q = tour.q
    assert tour.ok.all()
    assert q[:, 0].max() == pytest.approx(2.0, abs=0.1)  # walks forward 2 m
    yaw = np.array([yaw_from_quat(x) for x in q[:, 3:7]])
    assert yaw[-1] == pytest.approx(np.pi / 2, abs=0.05)  # turns 90°
    assert 0.52 < q[:, 2].min() < 0.60  # crouches to a pelvis height of ~0.55 m
    with pytest.raises(ConfigError, match="available"):
        HumanMotion("jump")


def _run(track: SkrTrack, drift: bool, heights: list, xs: list) -> dict:
    def on_tick(k, cmd, info):
        s = robot.read_state()
        assert s.base_pos_m is not None
        heights.append(s.base_pos_m[2])
        xs.append(s.base_pos_m[0])

    with MujocoSimRobot(table=False) as robot:  # the G1 with its grippers
        r = run_lockstep(
            robot,
            lambda t: track.reference_at(t, stamp_ns=int(1e9 + t * 1e9), seq=int(round(t * 50))),
            track.duration_s + 1.0,
            ControllerConfig(drift=DriftConfig(enabled=drift)),
            on_tick=on_tick,
        )
    return r.summary()


def test_skr_tour_tracked_without_falling_and_correction_bounded(tour):
    res = {}
    for drift in (False, True):
        heights: list = []
        xs: list = []
        s = _run(tour, drift, heights, xs)
        assert not s["fell"] and s["final_mode"] == "active"
        assert s["mean_joint_error_rad"] < 0.12
        assert max(xs) > 1.5  # the G1 walked forward most of the 2 m
        assert min(heights) < 0.62  # and crouched
        res[drift] = s
    # The heading is corrected over the tour, and the position is no worse for it.
    assert res[True]["final_yaw_error_rad"] < res[False]["final_yaw_error_rad"]
    assert res[True]["final_root_error_m"] < res[False]["final_root_error_m"] + 0.1


def test_walk_drift_corrected():
    walk = SkrTrack(HumanMotion("walk").frames())
    res = {drift: _run(walk, drift, [], []) for drift in (False, True)}
    assert not res[True]["fell"] and not res[False]["fell"]
    assert res[True]["final_root_error_m"] < 0.6 * res[False]["final_root_error_m"]
    assert res[True]["final_yaw_error_rad"] < res[False]["final_yaw_error_rad"]


def _target(v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)) -> ReferenceTarget:
    return ReferenceTarget(
        np.array([1.0, 0.0, 0.75]),
        np.array([1.0, 0, 0, 0]),
        np.zeros(29),
        np.zeros(29),
        np.array(v, float),
        np.array(w, float),
    )


def _state(base_pos_m, base_quat) -> RobotState:
    """A robot standing still at ``base_pos_m`` with heading ``base_quat``."""
    return RobotState(
        stamp_ns=1,
        q=np.zeros(29),
        dq=np.zeros(29),
        tau=np.zeros(29),
        imu_quat=np.array([1, 0, 0, 0]),
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
        base_pos_m=np.array(base_pos_m, float),
        base_quat=np.array(base_quat, float),
        base_lin_vel=np.zeros(3),
    )


def test_drift_correction_is_gated_by_reference_motion_and_bounded():
    cfg = DriftConfig(enabled=True, gate_floor=0.0)  # the motion gates alone
    state = _state([0.0, 0.0, 0.75], [np.cos(0.25), 0, 0, np.sin(0.25)])
    corr = DriftCorrector(cfg, 0.02)
    still = corr(_target(), state)  # a standing reference: no correction at all
    np.testing.assert_array_equal(still.root_lin_vel_w, 0)
    np.testing.assert_array_equal(still.root_ang_vel_w, 0)
    sway = [
        corr(_target(v=(0.0, 0.15 * (-1) ** (k // 35), 0)), state) for k in range(140)
    ]  # foot to foot
    assert corr.gate == 0.0 and np.linalg.norm(sway[-1].root_lin_vel_w) == pytest.approx(0.15)
    for _ in range(200):  # 1 m behind, walking: corrected, within the limits
        walking = corr(_target(v=(0.3, 0, 0)), state)
    assert corr.gate == 1.0
    assert (
        0.3
        < np.linalg.norm(walking.root_lin_vel_w[:2])
        <= 0.3 + cfg.max_correction_m_s * np.sqrt(2) + 1e-9
    )
    assert walking.root_ang_vel_w[2] == pytest.approx(
        -cfg.max_yaw_correction_rad_s
    )  # yaw error 0.5 rad, clipped
    for _ in range(500):  # the reference stops: the gate closes
        after = corr(_target(), state)
    assert corr.gate == 0.0 and np.linalg.norm(after.root_lin_vel_w) < 1e-12
    # Inside the deadband nothing changes even fully gated.
    near = dataclasses.replace(
        state, base_pos_m=np.array([0.99, 0.0, 0.75]), base_quat=np.array([1.0, 0, 0, 0])
    )
    out = correct_drift(_target(), near, cfg, gate=1.0)
    np.testing.assert_allclose(out.root_lin_vel_w, 0, atol=1e-12)


def test_default_correction_holds_a_standing_reference():
    """By default (gate floor 1) a standing reference 1 m ahead is corrected at full gain."""
    cfg = DriftConfig(enabled=True)
    state = _state([0.9, 0.0, 0.75], [1.0, 0, 0, 0])
    out = DriftCorrector(cfg, 0.02)(_target(), state)  # the reference stands at x = 1
    expected = cfg.kp_pos * (0.1 - cfg.deadband_m)
    np.testing.assert_allclose(out.root_lin_vel_w[:2], [expected, 0.0], atol=1e-9)
