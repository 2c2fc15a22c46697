"""SKR on the real G1 model: leg scaling, recovery of FK targets, limits, bad input, temporal
consistency."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError, NonFiniteError, QuaternionError, RetargetError, ShapeError
from common.g1 import K5, K7, Keypoint, joint_index
from common.kinematics import G1Kinematics, random_stance, smooth_stance_trajectory
from common.messages import KeypointFrame
from common.walks import load_walk
from services.retarget import (
    InvalidKeypointError,
    MissingKeypointError,
    RetargetResult,
    SkrConfig,
    SkrRetargeter,
    UnreachableKeypointError,
    available_retargeters,
    human_from_robot_poses,
    make_retargeter,
    targets_from_pelvis_frame,
)
from services.retarget.skr import TWIST2_STANDING_KNEE_RAD, calibrated_leg_scale

#: Largest joint step between consecutive 90 Hz frames on a smooth input [rad]: 13.5 rad/s,
#: below every G1 actuator's velocity limit (20-37 rad/s) and far below a jump to another
#: IK branch (an elbow or wrist flip is >= 1 rad); the input itself moves <= 0.035 rad/frame.
MAX_JOINT_STEP_RAD = 0.15
COLD = SkrConfig(max_iters=(30, 100), height_mode="none", align_xy=False, align_yaw=False)


@pytest.fixture(scope="module")
def kin() -> G1Kinematics:
    return G1Kinematics()


@pytest.fixture(scope="module")
def skr(kin) -> SkrRetargeter:
    return SkrRetargeter(kinematics=kin)


@pytest.fixture(scope="module")
def stance(kin) -> np.ndarray:
    return random_stance(kin, np.random.default_rng(7), crouch=0.5)


def _frame(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray | None = None) -> KeypointFrame:
    valid = np.ones(len(pos), bool) if valid is None else valid
    return KeypointFrame(stamp_ns=0, pos_m=pos, quat=quat, valid=valid)


def test_leg_scaling_touches_only_foot_and_knee_z(kin, stance):
    skr = SkrRetargeter(
        SkrConfig(num_keypoints=7, height_mode="none", align_xy=False, align_yaw=False), kin
    )
    human = KeypointFrame.from_poses(kin.keypoint_poses(stance, K7))
    targets = skr.adjust(human)
    pelvis_z = human.pos_m[0, 2]
    for i, kp in enumerate(K7):
        expected = human.pos_m[i].copy()
        if kp in (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT, Keypoint.LEFT_KNEE, Keypoint.RIGHT_KNEE):
            expected[2] = pelvis_z + 0.75 * (expected[2] - pelvis_z)
        np.testing.assert_allclose(targets[i, :3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(
        targets[:, :3, :3], kin.keypoint_poses(stance, K7)[:, :3, :3], atol=1e-12
    )


def test_floor_and_xy_alignment_put_the_feet_on_the_floor(kin, stance):
    skr = SkrRetargeter(SkrConfig(align_yaw=False), kin)
    skr.reset()
    human = human_from_robot_poses(kin.keypoint_poses(stance, K5))
    moved = _frame(human.pos_m + (3.0, -2.0, 0.4), human.quat)  # tracking origin elsewhere
    targets = skr.adjust(moved)
    assert min(targets[1, 2, 3], targets[2, 2, 3]) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(
        targets[0, :2, 3], skr.q[:2], atol=1e-12
    )  # pelvis on the reset pelvis (x, y)
    robot = kin.keypoint_poses(stance, K5)
    np.testing.assert_allclose(
        targets[:, :3, 3] - targets[0, :3, 3], robot[:, :3, 3] - robot[0, :3, 3], atol=1e-12
    )


def test_tcp_world_height_keeps_the_tcps_where_the_human_put_them(kin, stance):
    """In a shared task world the floor shift moves pelvis and feet, not the TCPs."""
    human = human_from_robot_poses(kin.keypoint_poses(stance, K5))
    pelvis_kept = SkrRetargeter(kinematics=kin).adjust(human)
    world = SkrRetargeter(SkrConfig(tcp_world_height=True), kin).adjust(human)
    tcps = [K5.index(Keypoint.LEFT_TCP), K5.index(Keypoint.RIGHT_TCP)]
    others = [i for i in range(len(K5)) if i not in tcps]
    np.testing.assert_allclose(world[tcps, 2, 3], human.pos_m[tcps, 2], atol=1e-12)
    np.testing.assert_allclose(world[others, :3, 3], pelvis_kept[others, :3, 3], atol=1e-12)
    assert abs(pelvis_kept[tcps[0], 2, 3] - human.pos_m[tcps[0], 2]) > 0.05  # a real shift


def test_calibrated_leg_scale_makes_the_operators_stance_the_g1s(kin):
    """The scripted operator (pelvis 0.95 m) standing retargets to the pelvis height of the G1
    standing with TWIST2's knee bend, its knees at that bend; the paper's 0.75 (its taller
    operator) squats it."""
    from services.capture.demonstrator import Demonstrator

    p = Demonstrator(5).pose_at(0.0)
    frame = KeypointFrame(stamp_ns=0, pos_m=p.pos_m, quat=p.quat, valid=np.ones(5, bool))
    lam = calibrated_leg_scale(frame, kin)
    standing_z = kin.standing_configuration(TWIST2_STANDING_KNEE_RAD)[2]
    calibrated = SkrRetargeter(SkrConfig(leg_scale=lam), kin).retarget(frame)
    paper = SkrRetargeter(SkrConfig(), kin).retarget(frame)
    assert calibrated.ok and abs(calibrated.q[2] - standing_z) < 0.005
    knees = [7 + joint_index(f"{side}_knee_joint") for side in ("left", "right")]
    np.testing.assert_allclose(calibrated.q[knees], TWIST2_STANDING_KNEE_RAD, atol=0.03)
    assert standing_z - paper.q[2] > 0.05
    upside_down = p.pos_m.copy()
    upside_down[K5.index(Keypoint.PELVIS), 2] = 0.0
    bad = KeypointFrame(stamp_ns=0, pos_m=upside_down, quat=p.quat, valid=np.ones(5, bool))
    with pytest.raises(RetargetError, match="above its feet"):
        calibrated_leg_scale(bad, kin)


def test_acceptance_ignores_rotations_the_ik_does_not_weight(kin):
    """K7 knees are weighted by position only: their frame's rotation (the operator's heading,
    not the G1 knee link's) does not flag a solve; once weighted, it does."""
    from services.capture.demonstrator import Demonstrator

    p = Demonstrator(7).pose_at(0.0)
    frame = KeypointFrame(stamp_ns=0, pos_m=p.pos_m, quat=p.quat, valid=np.ones(7, bool))
    cfg = SkrConfig(num_keypoints=7)
    knees = [K7.index(Keypoint.LEFT_KNEE), K7.index(Keypoint.RIGHT_KNEE)]
    r = SkrRetargeter(cfg, kin).retarget(frame)
    assert r.rot_residual_rad[knees].max() > cfg.accept_rot_rad  # what used to flag it
    assert r.ok
    weighted = dict(cfg.stage2) | {
        Keypoint.LEFT_KNEE: (5.0, 1e-9),
        Keypoint.RIGHT_KNEE: (5.0, 1e-9),
    }
    assert not SkrRetargeter(SkrConfig(num_keypoints=7, stage2=weighted), kin).retarget(frame).ok


def _heading(rot: np.ndarray) -> float:
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def _at(q: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """``q`` with its root at (x, y) and heading ``yaw`` [rad] (an upright root)."""
    q = q.copy()
    q[0:2] = x, y
    q[3:7] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)
    return q


def test_heading_alignment_turns_a_demonstration_that_starts_130_deg_off(kin):
    """The operator faces 130 deg, the robot -20 deg: the reference starts as the robot stands.

    Then the operator steps 0.3 m forward and turns 15 deg: the reference does the same in
    the robot's heading frame. With ``align_yaw`` off the reference faces the operator's way.
    """
    stand = kin.standing_configuration()
    robot = _at(stand, 0.5, -0.3, np.radians(-20))
    human0 = _at(stand, 2.0, 1.0, np.radians(130))
    fwd = np.array([np.cos(np.radians(130)), np.sin(np.radians(130))])
    x1, y1 = human0[:2] + 0.3 * fwd
    human1 = _at(stand, x1, y1, np.radians(145))
    skr = SkrRetargeter(SkrConfig(num_keypoints=7, max_iters=(30, 100)), kin)
    skr.reset(robot)
    frames = [human_from_robot_poses(kin.keypoint_poses(q, K7)) for q in (human0, human1)]
    first, second = (skr.retarget(f) for f in frames)
    start = kin.keypoint_poses(first.q, K7)
    assert np.degrees(_heading(start[0, :3, :3])) == pytest.approx(-20.0, abs=0.2)
    np.testing.assert_allclose(start[0, :2, 3], robot[:2], atol=2e-3)
    np.testing.assert_allclose(  # the whole body as the operator's, in the pelvis frame
        kin.keypoint_poses_in_pelvis(first.q, K7)[:, :3, 3],
        kin.keypoint_poses_in_pelvis(human0, K7)[:, :3, 3],
        atol=5e-3,
    )
    end = kin.keypoint_poses(second.q, K7)
    assert np.degrees(_heading(end[0, :3, :3])) == pytest.approx(-5.0, abs=0.2)
    robot_fwd = np.array([np.cos(np.radians(-20)), np.sin(np.radians(-20))])
    np.testing.assert_allclose(end[0, :2, 3] - start[0, :2, 3], 0.3 * robot_fwd, atol=2e-3)

    unaligned = SkrRetargeter(SkrConfig(num_keypoints=7, max_iters=(30, 100), align_yaw=False), kin)
    unaligned.reset(robot)
    kept = kin.keypoint_poses(unaligned.retarget(frames[0]).q, (Keypoint.PELVIS,))[0]
    assert np.degrees(_heading(kept[:3, :3])) == pytest.approx(130.0, abs=0.2)
    np.testing.assert_allclose(kept[:2, 3], robot[:2], atol=2e-3)


def test_real_walk_survives_the_round_trip_through_skr(kin):
    """A recorded walk (6 m, turns, starting 76 deg off the robot) as K7 human keypoints.

    The reference's keypoints in its pelvis frame are the walk's within a few mm, and its
    path is the walk's path turned onto the robot's start (heading alignment).
    """
    walk = load_walk("0807_yanjie_walk_003")
    frames = walk.q[: int(8 * 30)]  # 8 s at the recording's 30 fps
    skr = SkrRetargeter(SkrConfig(num_keypoints=7), kin)
    skr.reset()  # the robot at the origin, heading 0
    pel_err, root = [], []
    for q in frames:
        result = skr.retarget(human_from_robot_poses(kin.keypoint_poses(q, K7)))
        d = kin.keypoint_poses_in_pelvis(result.q, K7) - kin.keypoint_poses_in_pelvis(q, K7)
        pel_err.append(np.linalg.norm(d[:, :3, 3], axis=1))
        root.append(result.q[:2])
    pel_err = np.array(pel_err) * 1e3
    assert np.percentile(pel_err, 99) < 2.0 and pel_err.max() < 5.0, (
        np.percentile(pel_err, 99),
        pel_err.max(),
    )
    psi = -_heading(kin.keypoint_poses(frames[0], (Keypoint.PELVIS,))[0][:3, :3])
    rz = np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])
    expected = (frames[:, :2] - frames[0, :2]) @ rz.T
    path_m = np.linalg.norm(np.diff(frames[:, :2], axis=0), axis=1).sum()
    assert path_m > 3.0  # the excerpt walks
    np.testing.assert_allclose(np.array(root) - root[0], expected, atol=0.01)


def test_recovers_fk_targets_of_random_stances(kin):
    """Cold start from the nominal pose (the hard case; a local minimum can cost the odd mm)."""
    skr = SkrRetargeter(COLD, kin)
    rng = np.random.default_rng(100)
    base_mm, tcp_mm, tcp_deg = [], [], []
    for _ in range(6):
        q = random_stance(kin, rng)
        skr.reset()
        result = skr.solve(kin.keypoint_poses(q, K5))
        assert (
            isinstance(result, RetargetResult)
            and result.q.shape == (36,)
            and result.q_low.shape == (15,)
        )
        assert len(result.iterations) == 2
        base_mm.append(1e3 * result.pos_residual_m[:3].max())  # pelvis and feet
        assert kin.within_limits(result.q)
        np.testing.assert_allclose(np.linalg.norm(result.q[3:7]), 1.0)
        tcp_mm.append(1e3 * result.pos_residual_m[3:].max())
        tcp_deg.append(np.degrees(result.rot_residual_rad[3:]).max())
    assert np.median(base_mm) < 5.0 and max(base_mm) < 20.0
    assert np.median(tcp_mm) < 10.0 and np.median(tcp_deg) < 5.0


def test_human_pipeline_recovers_robot_pose(kin, stance):
    skr = SkrRetargeter(SkrConfig(max_iters=(30, 100), align_yaw=False), kin)
    skr.reset()  # nominal pose, pelvis (x, y) = (0, 0) as the stance's; the stance's heading kept
    result = skr.retarget(human_from_robot_poses(kin.keypoint_poses(stance, K5)))
    robot = kin.keypoint_poses(result.q, K5)
    truth = kin.keypoint_poses(stance, K5)
    assert np.linalg.norm(robot[:3, :3, 3] - truth[:3, :3, 3], axis=1).max() < 5e-3
    assert np.linalg.norm(robot[3:, :3, 3] - truth[3:, :3, 3], axis=1).max() < 10e-3


def test_k7_layout_and_q_low(kin, stance):
    skr = SkrRetargeter(
        SkrConfig(
            num_keypoints=7,
            max_iters=(30, 100),
            height_mode="none",
            align_xy=False,
            align_yaw=False,
        ),
        kin,
    )
    result = skr.solve(kin.keypoint_poses(stance, K7))
    assert result.keypoints == K7 and result.pos_residual_m.shape == (7,)
    assert result.pos_residual_m.max() < 10e-3
    np.testing.assert_array_equal(result.q_low, result.q[7:22])


def test_unreachable_target_respects_limits_and_is_flagged(kin, skr):
    q = kin.standing_configuration()
    targets = kin.keypoint_poses(q, K5)
    targets[3, :3, 3] += (1.0, 0.3, 0.2)  # left TCP 1 m beyond the arm's reach
    skr.reset(q)
    result = skr.solve(targets)
    assert kin.within_limits(result.q)
    assert not result.ok and result.pos_residual_m[3] > 0.05


def _human(kin, q) -> KeypointFrame:
    return human_from_robot_poses(kin.keypoint_poses(q, K5))


def test_bad_input_raises_typed_errors(kin, skr):
    good = _human(kin, kin.standing_configuration())
    skr.reset()
    skr.retarget(good)
    # NaN, a zero quaternion or a layout that is neither K5 nor K7 never make a frame.
    nan = good.pos_m.copy()
    nan[3, 1] = np.nan
    with pytest.raises(NonFiniteError):
        _frame(nan, good.quat)
    zero = good.quat.copy()
    zero[1] = 0.0
    with pytest.raises(QuaternionError):
        _frame(good.pos_m, zero)
    with pytest.raises(ShapeError):
        _frame(good.pos_m[:4], good.quat[:4])
    far = good.pos_m.copy()
    far[4] += (5.0, 0.0, 0.0)
    with pytest.raises(UnreachableKeypointError, match="right_tcp"):
        skr.retarget(_frame(far, good.quat))
    with pytest.raises(MissingKeypointError, match="right_foot"):
        skr.retarget(_frame(good.pos_m, good.quat, np.array([1, 1, 0, 1, 1], bool)))
    k7 = human_from_robot_poses(kin.keypoint_poses(kin.standing_configuration(), K7))
    with pytest.raises(MissingKeypointError, match="K5"):
        skr.retarget(k7)
    bad_targets = kin.keypoint_poses(kin.standing_configuration(), K5)
    bad_targets[2, 0, 3] = np.inf
    with pytest.raises(InvalidKeypointError):
        skr.solve(bad_targets)
    for err in (InvalidKeypointError, UnreachableKeypointError, MissingKeypointError):
        assert issubclass(err, RetargetError)


def test_smooth_trajectory_has_no_joint_jumps(kin):
    traj = smooth_stance_trajectory(kin, 270, seed=1)
    skr = SkrRetargeter(kinematics=kin)
    skr.reset(traj[0])
    qs, worst = [], 0.0
    for q in traj:
        result = skr.retarget(_human(kin, q))
        qs.append(result.q)
        worst = max(worst, result.pos_residual_m.max())
        assert kin.within_limits(result.q)
    step = np.abs(np.diff(np.array(qs)[:, 7:], axis=0)).max()
    assert step < MAX_JOINT_STEP_RAD
    assert worst < 10e-3


def test_deployment_targets_from_pelvis_frame(kin, stance):
    rel = kin.keypoint_poses_in_pelvis(stance, K5)
    np.testing.assert_allclose(
        targets_from_pelvis_frame(kin, stance, rel), kin.keypoint_poses(stance, K5), atol=1e-12
    )


def test_config_validation_and_registry():
    with pytest.raises(ConfigError, match="height_mode"):
        SkrConfig(height_mode="ceiling")
    with pytest.raises(RetargetError.__mro__[1]):  # FrameError lists the valid layouts
        SkrConfig(num_keypoints=6)
    assert set(available_retargeters()) >= {"skr", "gmr"}
    with pytest.raises(ConfigError, match=r"available retargeters: gmr \(GmrConfig\), skr"):
        make_retargeter(COLD.__class__)  # the type, not a config


def test_gmr_baseline_same_interface(kin, stance):
    from services.retarget.gmr import GmrConfig

    gmr = make_retargeter(GmrConfig(), kinematics=kin)
    assert gmr.name == "gmr"
    gmr.reset(kin.standing_configuration())
    result = gmr.retarget(_human(kin, stance))
    assert isinstance(result, RetargetResult)
    assert result.q.shape == (36,) and result.q_low.shape == (15,) and len(result.iterations) == 2
    assert np.all(np.isfinite(result.pos_residual_m))
    human = _human(kin, stance)
    with pytest.raises(MissingKeypointError, match="pelvis"):
        gmr.retarget(_frame(human.pos_m, human.quat, np.array([0, 1, 1, 1, 1], bool)))


def test_deployment_reg_weight_holds_a_stretched_knee_under_millimetre_jitter(kin):
    """Policy targets: the robot's own keypoints ±5 mm per step, knees nearly straight.

    With the collection λ_q the pelvis–foot jitter swings the knee past straight onto its
    lower limit, where a shorter leg is out of the IK's reach (flagged solves); the
    deployment λ_q keeps every solve within the bounds and the knee near the robot's.
    """
    from services.retarget.service import RetargetConfig

    q0 = kin.standing_configuration(knee_rad=0.1)
    pel = kin.keypoint_poses_in_pelvis(q0, K5)
    base = kin.keypoint_poses(q0, (Keypoint.PELVIS,))[0]
    figures = {}
    for reg in (SkrConfig().reg_weight, RetargetConfig().deployment_reg_weight):
        rng = np.random.default_rng(0)
        skr = SkrRetargeter(SkrConfig(height_mode="none", reg_weight=reg), kin)
        skr.reset(q0)
        knees, flags = [], 0
        for _ in range(100):
            t = pel.copy()
            t[:, :3, 3] += rng.uniform(-0.005, 0.005, (5, 3))
            r = skr.solve(base @ t)
            flags += not r.ok
            knees.append(r.q[7 + 3])
        figures[reg] = flags, float(np.abs(np.diff(knees)).max())
    (flags_c, jump_c), (flags_d, jump_d) = figures.values()
    assert flags_d == 0 and flags_c > 0, figures
    assert jump_d < 0.5 * jump_c, figures
