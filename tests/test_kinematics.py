"""G1Kinematics against MuJoCo's FK of the same MJCF, conventions and the stance samplers."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.errors import FrameError
from common.g1 import K5, K7, Keypoint, KeypointFrames, layout
from common.geometry import mat_from_quat
from common.kinematics import NQ, NV, G1Kinematics, random_stance, smooth_stance_trajectory

SITES = ("left_foot", "right_foot", "left_palm", "right_palm", "imu_in_pelvis", "imu_in_torso")


@pytest.fixture(scope="module")
def kin() -> G1Kinematics:
    return G1Kinematics()


@pytest.fixture(scope="module")
def mj(kin):
    model = mujoco.MjModel.from_xml_path(kin.mjcf_path)
    return model, mujoco.MjData(model)


def random_q(rng: np.random.Generator, kin: G1Kinematics) -> np.ndarray:
    quat = rng.normal(size=4)
    joints = rng.uniform(kin.lower, kin.upper)
    return kin.configuration(joints, rng.normal(size=3), quat / np.linalg.norm(quat))


def test_sizes_and_limits_match_g1_description(kin):
    from common.g1 import POS_LOWER, POS_UPPER

    assert kin.model.nq == NQ == 36 and kin.model.nv == NV == 35
    np.testing.assert_allclose(kin.lower, POS_LOWER, atol=1e-6)
    np.testing.assert_allclose(kin.upper, POS_UPPER, atol=1e-6)


def test_sites_agree_with_mujoco_fk(kin, mj):
    model, data = mj
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = random_q(rng, kin)
        data.qpos[:] = q  # MuJoCo's free joint is (pos, quat wxyz): our convention
        mujoco.mj_kinematics(model, data)
        expected = np.array([data.site(n).xpos for n in SITES])
        np.testing.assert_allclose(kin.site_positions(q, SITES), expected, atol=1e-6)


def test_keypoint_frames_agree_with_mujoco(kin, mj):
    model, data = mj
    frames = KeypointFrames()
    rng = np.random.default_rng(1)
    q = random_q(rng, kin)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    poses = kin.keypoint_poses(q, K7)
    for kp, pose in zip(K7, poses, strict=True):
        name = frames.parent[kp]
        try:
            obj = data.site(name)
        except KeyError:
            obj = data.body(name)
        pos, rot = obj.xpos, obj.xmat.reshape(3, 3)
        np.testing.assert_allclose(pose[:3, 3], pos + rot @ frames.offset(kp), atol=1e-6)
        np.testing.assert_allclose(pose[:3, :3], rot, atol=1e-6)


def test_root_quaternion_convention_is_wxyz(kin):
    q = kin.standing_configuration()
    yaw = np.pi / 3
    q[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    pelvis = kin.keypoint_poses(q, (Keypoint.PELVIS,))[0]
    np.testing.assert_allclose(pelvis[:3, :3], mat_from_quat(q[3:7]), atol=1e-12)
    np.testing.assert_allclose(kin.from_pin(kin.to_pin(q)), q)


def test_layouts_and_pelvis_frame(kin):
    assert layout(5) == K5 and layout(7) == K7 and K7[:5] == K5
    with pytest.raises(FrameError, match="valid layouts"):
        layout(6)
    q = kin.standing_configuration()
    rel = kin.keypoint_poses_in_pelvis(q, K5)
    assert rel.shape == (5, 4, 4)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)  # the pelvis in its own frame


def test_jacobians_match_finite_differences(kin):
    rng = np.random.default_rng(2)
    q_pin = kin.to_pin(random_q(rng, kin))
    fids = kin.frame_ids(K7)
    pos, rot, jac = np.zeros((7, 3)), np.zeros((7, 3, 3)), np.zeros((42, NV))
    kin.linearize(q_pin, fids, pos, rot, jac)
    eps = 1e-6
    for i in rng.choice(NV, 8, replace=False):
        dq = np.zeros(NV)
        dq[i] = eps
        p2, r2 = np.zeros((7, 3)), np.zeros((7, 3, 3))
        kin.forward(kin.integrate(q_pin, dq), fids, p2, r2)
        for k in range(7):
            np.testing.assert_allclose((p2[k] - pos[k]) / eps, jac[6 * k : 6 * k + 3, i], atol=1e-4)
            np.testing.assert_allclose(
                kin.log3(r2[k] @ rot[k].T) / eps, jac[6 * k + 3 : 6 * k + 6, i], atol=1e-4
            )


def test_bad_configuration_and_keypoint_raise(kin):
    with pytest.raises(FrameError):
        kin.keypoint_poses(np.zeros(30))
    with pytest.raises(FrameError, match="available"):
        kin.frame_id("nose")


def test_random_stances_are_feasible_with_flat_feet(kin):
    rng = np.random.default_rng(3)
    heights = []
    for _ in range(10):
        q = random_stance(kin, rng)
        assert kin.within_limits(q)
        feet = kin.keypoint_poses(q, (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT))
        np.testing.assert_allclose(feet[:, 2, 3], 0.0, atol=1e-8)
        np.testing.assert_allclose(feet[:, 2, 2], 1.0, atol=1e-10)  # sole normal vertical
        heights.append(q[2])
    assert min(heights) < 0.65 < max(heights)  # crouching and standing both drawn


def test_smooth_trajectory_keeps_feet_on_floor(kin):
    traj = smooth_stance_trajectory(kin, 200)
    for q in traj[::20]:
        assert kin.within_limits(q)
        feet = kin.keypoint_poses(q, (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT))
        np.testing.assert_allclose(feet[:, 2, 3], 0.0, atol=1e-8)
        np.testing.assert_allclose(feet[:, 2, 2], 1.0, atol=1e-10)
    assert np.abs(np.diff(traj[:, 7:], axis=0)).max() < 0.05
