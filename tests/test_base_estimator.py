"""The leg-odometry base estimator against MuJoCo's ground truth (real Pinocchio, real MuJoCo).

The long runs (the SKR tour, a 60 s walk) are ``benchmarks/base_estimator.py``; here the
2 m SKR walk in lockstep, with the truth and with it hidden from the controller.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.base_estimator import lockstep_figures, track_of
from common.base_estimator import SOLE_POINTS_M, SOLE_RADIUS_M, BaseEstimator
from common.errors import NonFiniteError
from common.geometry import mat_from_quat
from services.robot.mujoco_sim import MujocoSimRobot


def test_sole_points_are_the_mjcf_capsule_ends():
    with MujocoSimRobot(table=False) as robot:
        m, d = robot.model, robot.data
        assert m is not None and d is not None
        for side in ("left", "right"):
            site = m.site(f"{side}_foot").id
            rot_s, pos_s = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
            ends = []
            for k in (2, 6):
                g = m.geom(f"{side}_foot{k}_collision").id
                assert m.geom_size[g][0] == pytest.approx(SOLE_RADIUS_M)
                axis = d.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g][1]
                for end in (d.geom_xpos[g] - axis, d.geom_xpos[g] + axis):
                    ends.append(rot_s.T @ (end - pos_s))  # in the foot keypoint's frame
            got = sorted(map(tuple, np.round(ends, 6)))
            want = sorted(map(tuple, np.round(SOLE_POINTS_M, 6)))
            np.testing.assert_allclose(got, want, atol=1e-4)


def test_standing_estimate_is_the_truth():
    with MujocoSimRobot(table=False, base_truth=False) as robot:
        robot.read_state()  # the estimate's origin: the start position
        for _ in range(25):  # settle on the hold gains, read at 50 Hz
            robot.advance(0.02)
            robot.read_state()
        s = robot.read_state()
        true, d = s.sim_qpos, robot.data
        assert s.base_pos_m is not None and s.base_quat is not None and s.base_lin_vel is not None
        assert true is not None and d is not None
        assert s.base_pos_m[2] == pytest.approx(true[2], abs=0.005)
        np.testing.assert_allclose(s.base_pos_m[:2], true[:2], atol=0.01)
        np.testing.assert_array_equal(s.base_quat, s.imu_quat)  # the IMU's orientation
        np.testing.assert_allclose(mat_from_quat(s.base_quat), mat_from_quat(true[3:7]), atol=1e-3)
        assert np.linalg.norm(s.base_lin_vel - d.qvel[0:3]) < 0.05


def test_bad_input_is_a_typed_error_and_counted():
    est = BaseEstimator()
    with MujocoSimRobot(table=False) as robot:
        good = robot.read_state()
    for q, quat in (
        (np.full(29, np.nan), good.imu_quat),
        (good.q[:12], good.imu_quat),
        (good.q, np.zeros(4)),
    ):
        with pytest.raises(NonFiniteError):
            est.update(q, quat, 0.0)
    assert est.rejected == 3
    ok = est.fill(good, 0.02)  # nothing of the bad input was kept
    assert ok.base_pos_m is not None and good.base_pos_m is not None
    assert abs(ok.base_pos_m[2] - good.base_pos_m[2]) < 0.005
    np.testing.assert_array_equal(ok.base_pos_m[:2], 0.0)


@pytest.fixture(scope="module")
def walk_runs() -> dict:
    track = track_of("walk")
    return {truth: lockstep_figures(track, truth) for truth in (True, False)}


def test_estimate_follows_the_truth_over_a_walk(walk_runs):
    est = walk_runs[False]
    assert est["height_rms_err_m"] < 0.01
    assert abs(est["height_drift_m"]) < 0.01
    assert est["path_m"] > 1.5  # the G1 walked
    assert est["xy_drift_per_m"] < 0.1
    assert est["vel_rms_err_m_s"] < 0.25


def test_controller_tracks_as_well_with_the_estimate(walk_runs):
    truth, est = walk_runs[True], walk_runs[False]
    for r in (truth, est):
        assert not r["fell"] and r["final_mode"] == "active"
    assert est["mean_joint_error_rad"] < truth["mean_joint_error_rad"] * 1.2 + 0.01
    assert est["final_root_drift_m"] < truth["final_root_drift_m"] + 0.15
    assert est["final_yaw_error_rad"] < truth["final_yaw_error_rad"] + 0.1
