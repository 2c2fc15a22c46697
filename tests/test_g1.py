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


def test_default_pose_is_the_twist2_checkpoints():
    """TWIST2's ONNX file carries no metadata_props; its q_default is stated in the README
    that ships beside it (from TWIST2's deploy code). The sim and the tracker use this one."""
    import re
    from pathlib import Path

    from services.robot.mujoco_sim import SimConfig
    from tracking.mjlab_onnx import read_metadata
    from tracking.twist2 import DEFAULT_TWIST2_POLICY, Twist2Tracker

    root = Path(__file__).resolve().parents[1]
    policy = root / DEFAULT_TWIST2_POLICY
    assert "default_joint_pos" not in read_metadata(policy)
    text = " ".join((policy.parent / "README.md").read_text().split())
    m = re.search(
        r"q_default: legs \[([^\]]+)\] each, waist (\S+), left arm \[([^\]]+)\], "
        r"right arm \[([^\]]+)\]",
        text,
    )
    assert m, "the README states q_default"
    leg, waist, left, right = (np.array(g.split(","), dtype=float) for g in m.groups())
    want = np.concatenate([leg, leg, np.full(3, float(waist[0])), left, right])
    np.testing.assert_array_equal(g1.DEFAULT_JOINT_POS, want)
    assert not g1.DEFAULT_JOINT_POS.flags.writeable
    np.testing.assert_array_equal(SimConfig().init_joint_pos, g1.DEFAULT_JOINT_POS)
    np.testing.assert_array_equal(Twist2Tracker().default_joint_pos, g1.DEFAULT_JOINT_POS)
