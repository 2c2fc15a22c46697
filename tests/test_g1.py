"""G1 constants against the compiled mjlab model (MuJoCo and Pinocchio)."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from common import g1
from common.assets import g1_mjcf_path


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(g1_mjcf_path()))


def test_joint_order_matches_model(mj_model):
    names = [mj_model.joint(i).name for i in range(1, mj_model.njnt)]
    assert tuple(names) == g1.JOINT_NAMES
    assert g1.NUM_JOINTS == 29


def test_position_limits_match_model(mj_model):
    ranges = np.array([mj_model.joint(n).range for n in g1.JOINT_NAMES])
    np.testing.assert_allclose(ranges[:, 0], g1.POS_LOWER)
    np.testing.assert_allclose(ranges[:, 1], g1.POS_UPPER)


def test_lower_body_is_legs_and_waist():
    names = [g1.JOINT_NAMES[i] for i in g1.LOWER_BODY_INDICES]
    assert len(names) == 15
    assert all(("hip" in n or "knee" in n or "ankle" in n or "waist" in n) for n in names)


def test_pinocchio_loads_same_file_with_free_flyer():
    model = pin.buildModelFromMJCF(str(g1_mjcf_path()))
    assert (model.nq, model.nv) == (36, 35)
    assert tuple(model.names[2:]) == g1.JOINT_NAMES
    np.testing.assert_allclose(model.lowerPositionLimit[7:], g1.POS_LOWER)


def test_keypoint_parent_frames_exist(mj_model):
    frames = g1.KeypointFrames()
    for kp in g1.K7:
        parent = frames.parent[kp]
        assert (
            mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, parent) >= 0
            or mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, parent) >= 0
        ), parent


def test_armature_matches_mjlab_values():
    # mjlab g1_constants: 5020 reflected inertia ~3.61e-3, 7520-22 ~2.55e-2, 4010 ~4.25e-3.
    assert g1.ARMATURE[g1.joint_index("left_elbow_joint")] == pytest.approx(0.003609725, rel=1e-6)
    assert g1.ARMATURE[g1.joint_index("left_knee_joint")] == pytest.approx(0.025101925, rel=1e-6)
    assert g1.ARMATURE[g1.joint_index("left_wrist_yaw_joint")] == pytest.approx(0.00425, rel=1e-6)
    assert g1.ARMATURE[g1.joint_index("left_ankle_pitch_joint")] == pytest.approx(
        2 * 0.003609725, rel=1e-6
    )
    assert g1.EFFORT_LIMIT[g1.joint_index("right_hip_roll_joint")] == 139.0


def test_layouts_and_bad_names():
    assert len(g1.layout(5)) == 5 and len(g1.layout(7)) == 7
    with pytest.raises(g1.FrameError, match="valid layouts"):
        g1.layout(6)
    with pytest.raises(g1.FrameError, match="available joints"):
        g1.joint_index("tail_joint")
