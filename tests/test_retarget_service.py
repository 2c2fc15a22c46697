"""The retarget service on a real Zenoh bus: references out, bad input flagged, never fatal."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from benchmarks.harness import wait_until
from common.bus import Bus
from common.errors import ConfigError
from common.g1 import K5
from common.geometry import mat_from_quat, quat_from_mat, quat_mul
from common.kinematics import G1Kinematics
from common.messages import ActionChunk, GripperState, KeypointFrame, RobotState, now_ns
from common.topics import (
    ACTION_CHUNK,
    GRIPPER,
    GRIPPER_COMMAND,
    HEARTBEAT,
    KEYPOINTS,
    LOWER_BODY,
    REFERENCE,
    ROBOT_STATE,
)
from services.retarget.service import RetargetConfig, run


@pytest.fixture(scope="module")
def human_pose():
    """K5 human keypoints of the G1 standing pose, legs stretched by 1/λ_leg."""
    kin = G1Kinematics()
    poses = kin.keypoint_poses(kin.standing_configuration(), K5)
    pos = poses[:, :3, 3].copy()
    pelvis = pos[0]
    for i in (1, 2):  # inverse leg scaling of the feet
        pos[i, 2] = pelvis[2] + (pos[i, 2] - pelvis[2]) / 0.75
    return pos, quat_from_mat(poses[:, :3, :3])


def frame(pos, quat, valid=None) -> KeypointFrame:
    return KeypointFrame(
        stamp_ns=now_ns(),
        pos_m=pos,
        quat=quat,
        valid=np.ones(len(pos), bool) if valid is None else valid,
    )


@pytest.fixture
def service(bus_config):
    stop = threading.Event()
    thread = threading.Thread(
        target=run, args=(RetargetConfig(bus=bus_config, heartbeat_period_s=0.1), stop)
    )
    thread.start()
    yield thread
    stop.set()
    thread.join(timeout=10)
    assert not thread.is_alive()


def test_keypoints_in_reference_and_q_low_out(service, bus_config, human_pose):
    pos, quat = human_pose
    with Bus(bus_config, "operator") as bus:
        refs, lows = bus.subscriber(REFERENCE), bus.subscriber(LOWER_BODY)
        pub = bus.publisher(KEYPOINTS)
        time.sleep(0.5)
        sent = [frame(pos, quat) for _ in range(20)]
        for msg in sent:
            pub.put(msg)
            time.sleep(0.011)
        assert wait_until(lambda: lows.received >= 20, 5.0)
        ref = refs.latest(max_age_s=2.0)
        assert ref.stamp_ns == sent[-1].stamp_ns
        assert ref.root_pos_m[2] == pytest.approx(pos[0, 2], abs=0.01)
        assert np.max(ref.residual_m) < 0.005
        q_low = lows.drain()[-1].joint_pos
        np.testing.assert_allclose(q_low, ref.joint_pos[:15])


def test_a_demonstration_starts_where_and_as_the_robot_stands(service, bus_config, human_pose):
    """The operator stands 2 m away facing 130 deg, the robot at (0.5, -0.3) facing -20 deg:
    the references start at the robot's measured pelvis position and heading. A state from
    another sender (a replay, a second publisher), sent after the bridge's, is ignored."""
    pos, quat = human_pose
    psi = np.radians(130.0)
    turn = np.array([np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2)])
    op_pos = pos @ mat_from_quat(turn).T + (2.0, 1.0, 0.0)
    op_quat = quat_mul(np.broadcast_to(turn, quat.shape), quat)
    robot_yaw = np.radians(-20.0)
    state = RobotState(
        stamp_ns=now_ns(),
        source="robot",
        q=G1Kinematics().standing_configuration()[7:],
        dq=np.zeros(29),
        tau=np.zeros(29),
        imu_quat=np.array([1.0, 0.0, 0.0, 0.0]),
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
        base_pos_m=np.array([0.5, -0.3, 0.75]),
        base_quat=np.array([np.cos(robot_yaw / 2), 0.0, 0.0, np.sin(robot_yaw / 2)]),
    )
    foreign = dataclasses.replace(state, base_pos_m=np.array([3.0, 3.0, 0.75]))
    with Bus(bus_config, "operator") as bus, Bus(bus_config, "robot") as robot:
        refs = bus.subscriber(REFERENCE, newest_only=False)  # every reference, the first too
        pub, states = bus.publisher(KEYPOINTS), robot.publisher(ROBOT_STATE)
        time.sleep(0.5)
        states.put(state)
        time.sleep(0.05)
        bus.publisher(ROBOT_STATE).put(dataclasses.replace(foreign, stamp_ns=now_ns()))
        time.sleep(0.1)
        for _ in range(5):
            pub.put(frame(op_pos, op_quat))
            time.sleep(0.011)
        assert wait_until(lambda: refs.received >= 5, 5.0)
        first = refs.drain()[0]
    np.testing.assert_allclose(first.root_pos_m[:2], (0.5, -0.3), atol=0.005)
    r = mat_from_quat(first.root_quat)
    assert np.degrees(np.arctan2(r[1, 0], r[0, 0])) == pytest.approx(-20.0, abs=1.0)


def test_gripper_widths_become_gripper_commands_with_their_stamps(service, bus_config):
    """Collection: each GripperState becomes a command on its stamp; a silent side keeps its
    last valid width, and nothing goes out before both sides had one."""
    with Bus(bus_config, "capture") as bus:
        got = []
        bus.subscriber(GRIPPER_COMMAND, callback=got.append)
        pub = bus.publisher(GRIPPER)
        time.sleep(0.5)
        sent = [
            GripperState(
                stamp_ns=now_ns(), width_m=np.array([0.05, 0.0]), valid=np.array([True, False])
            ),
            GripperState(
                stamp_ns=now_ns() + 1, width_m=np.array([0.04, 0.08]), valid=np.array([True, True])
            ),
            GripperState(
                stamp_ns=now_ns() + 2, width_m=np.array([0.03, 0.0]), valid=np.array([True, False])
            ),
        ]
        for msg in sent:
            pub.put(msg)
            time.sleep(0.02)
        assert wait_until(lambda: len(got) >= 2, 5.0)
        time.sleep(0.2)
    assert [c.stamp_ns for c in got] == [sent[1].stamp_ns, sent[2].stamp_ns]
    np.testing.assert_array_equal(got[0].width_m, [0.04, 0.08])
    np.testing.assert_array_equal(got[1].width_m, [0.03, 0.08])


def test_held_widths_are_commanded_squeezed(bus_config):
    """grip_squeeze_m: a width below grip_held_below_m goes out that much narrower (at least
    0), an open one as measured."""
    stop = threading.Event()
    cfg = RetargetConfig(bus=bus_config, grip_squeeze_m=0.02, grip_held_below_m=0.075)
    thread = threading.Thread(target=run, args=(cfg, stop))
    thread.start()
    try:
        with Bus(bus_config, "capture") as bus:
            got = []
            bus.subscriber(GRIPPER_COMMAND, callback=got.append)
            pub = bus.publisher(GRIPPER)
            time.sleep(0.5)
            for widths in ([0.08, 0.03], [0.01, 0.074]):
                pub.put(
                    GripperState(
                        stamp_ns=now_ns(), width_m=np.array(widths), valid=np.ones(2, bool)
                    )
                )
                time.sleep(0.02)
            assert wait_until(lambda: len(got) >= 2, 5.0)
    finally:
        stop.set()
        thread.join()
    np.testing.assert_allclose(got[0].width_m, [0.08, 0.01])
    np.testing.assert_allclose(got[1].width_m, [0.0, 0.054])
    with pytest.raises(ConfigError, match="grip_squeeze_m"):
        RetargetConfig(grip_squeeze_m=-0.01)


def test_bad_input_is_flagged_and_the_service_keeps_running(service, bus_config, human_pose):
    pos, quat = human_pose
    with Bus(bus_config, "operator") as bus:
        refs, beats = bus.subscriber(REFERENCE), bus.subscriber(HEARTBEAT, service="retarget")
        pub = bus.publisher(KEYPOINTS)
        time.sleep(0.5)
        far = pos.copy()
        far[3] += [5.0, 0.0, 0.0]  # a TCP 5 m away
        missing = np.array([True, True, True, False, True])
        nan = pos.copy()
        nan[1, 0] = np.nan
        pub.put(frame(far, quat))
        pub.put(frame(pos, quat, valid=missing))
        # NaN and a zero quaternion cannot even be built as messages; send them raw.
        from common.messages import encode

        good = encode(frame(pos, quat))
        bus.session.put(bus.key(KEYPOINTS), good.replace(pos[1].tobytes(), nan[1].tobytes()))
        zero = quat.copy()
        zero[0] = 0.0
        bus.session.put(bus.key(KEYPOINTS), good.replace(quat.tobytes(), zero.tobytes()))
        time.sleep(0.5)
        assert refs.received == 0, "no reference may come out of bad input"
        pub.put(frame(pos, quat))
        assert wait_until(lambda: refs.received == 1, 5.0)

        expected = {
            "UnreachableKeypointError",
            "MissingKeypointError",
            "NonFiniteError",
            "QuaternionError",
        }
        last = []

        def flagged():
            last.extend(beats.drain())
            return last and expected <= set(last[-1].errors) and last[-1].last_error

        assert wait_until(flagged, 5.0), last[-1].errors if last else "no heartbeat"
        assert service.is_alive()


def test_out_of_reach_target_gives_a_flagged_reference(service, bus_config, human_pose):
    pos, quat = human_pose
    with Bus(bus_config, "operator") as bus:
        refs, beats = bus.subscriber(REFERENCE), bus.subscriber(HEARTBEAT, service="retarget")
        pub = bus.publisher(KEYPOINTS)
        time.sleep(0.5)
        reach = pos.copy()
        reach[3] = pos[0] + [1.0, 0.3, 0.1]  # left TCP 1 m ahead of the pelvis: beyond the G1's arm
        pub.put(frame(reach, quat))
        assert wait_until(lambda: refs.received == 1, 5.0)
        ref = refs.latest(max_age_s=2.0)
        assert not ref.ok and ref.residual_m[3] > 0.05
        last = []
        assert wait_until(
            lambda: last.extend(beats.drain()) or (last and "ResidualError" in last[-1].errors), 5.0
        )
        assert "left_tcp" in last[-1].last_error


def test_glitch_and_skewed_frames_are_rejected_by_class_and_good_frames_keep_flowing(
    service, bus_config, human_pose
):
    pos, quat = human_pose
    with Bus(bus_config, "operator") as bus:
        got = []  # the reference topic keeps only the newest sample: collect every one
        refs = bus.subscriber(REFERENCE, callback=got.append)
        beats = bus.subscriber(HEARTBEAT, service="retarget")
        pub = bus.publisher(KEYPOINTS)
        time.sleep(0.5)
        bad = {"KeypointJumpError": 0, "FutureStampError": 0, "StaleStampError": 0}
        good = []
        for i in range(60):
            if i % 6 == 2:
                pub.put(frame(pos + [5.0, 0.0, 0.0], quat))  # the whole body 5 m away
                bad["KeypointJumpError"] += 1
            elif i % 6 == 4:
                msg = frame(pos, quat)
                skew = (
                    3600 * 10**9 if i % 12 == 4 else -1200 * 10**9
                )  # an hour ahead; a 20-minute-old replay
                pub.put(
                    KeypointFrame(
                        stamp_ns=msg.stamp_ns + skew, pos_m=pos, quat=quat, valid=msg.valid
                    )
                )
                bad["FutureStampError" if skew > 0 else "StaleStampError"] += 1
            else:
                good.append(frame(pos, quat))
                pub.put(good[-1])
            time.sleep(0.011)
        assert wait_until(lambda: refs.received >= len(good), 5.0)
        time.sleep(0.2)
        assert [r.stamp_ns for r in got] == [m.stamp_ns for m in good]
        assert all(abs(r.root_pos_m[0] - got[0].root_pos_m[0]) < 0.01 for r in got)
        last = []

        def counted():
            last.extend(beats.drain())
            return last and all(last[-1].errors.get(k) == n for k, n in bad.items())

        assert wait_until(counted, 5.0), (bad, last[-1].errors if last else "no heartbeat")
        assert last[-1].info["segments"] == 0
        assert service.is_alive()


@pytest.fixture
def deployment(bus_config):
    stop = threading.Event()
    cfg = RetargetConfig(bus=bus_config, mode="deployment", heartbeat_period_s=0.1)
    thread = threading.Thread(target=run, args=(cfg, stop))
    thread.start()
    yield cfg
    stop.set()
    thread.join(timeout=10)
    assert not thread.is_alive()


def test_deployment_bounds_wild_chunk_steps_and_holds_flagged_solves(deployment, bus_config):
    kin = G1Kinematics()
    q0 = kin.standing_configuration()
    poses = kin.keypoint_poses(q0, K5)
    rel = np.linalg.inv(poses[0]) @ poses  # targets in the query-time pelvis frame
    h_steps, dt_ns = 12, 33_333_333
    pos = np.repeat(rel[None, :, :3, 3], h_steps, axis=0)
    pos[3:, 3] += [5.0, 0.0, 0.0]  # from step 3 on, the left TCP target is 5 m ahead
    quat = np.repeat(quat_from_mat(rel[:, :3, :3])[None], h_steps, axis=0)
    widths = np.c_[np.linspace(0.09, 0.0, h_steps), np.linspace(0.0, 0.09, h_steps)]
    with Bus(bus_config, "policy") as bus:
        got, grips = [], []
        refs = bus.subscriber(REFERENCE, callback=got.append)
        bus.subscriber(GRIPPER_COMMAND, callback=grips.append)
        beats = bus.subscriber(HEARTBEAT, service="retarget")
        pub = bus.publisher(ACTION_CHUNK)
        time.sleep(0.5)
        t0 = now_ns() + 200_000_000
        stamps = t0 + dt_ns * np.arange(h_steps)
        pub.put(
            ActionChunk(
                stamp_ns=now_ns(),
                pos_m=pos,
                quat=quat,
                gripper_width_m=widths,
                step_stamps_ns=stamps,
                pelvis_pos_m=poses[0, :3, 3],
                pelvis_quat=quat_from_mat(poses[0, :3, :3]),
            )
        )
        assert wait_until(
            lambda: refs.received >= h_steps - 2 and now_ns() > stamps[-1] + 200_000_000, 5.0
        )
        # Each executed step's widths go out on its stamp, flagged (held) steps included.
        step_of = {int(t): h for h, t in enumerate(stamps)}
        assert {r.stamp_ns for r in got} <= {c.stamp_ns for c in grips}
        assert len(grips) >= h_steps - 2
        for c in grips:
            np.testing.assert_array_equal(c.width_m, widths[step_of[c.stamp_ns]])
        # One reference per step on the step's stamp (a step that fell due with a later one is
        # dropped).
        assert set(r.stamp_ns for r in got) <= set(stamps) and len(got) >= h_steps - 2
        assert all(r.ok for r in got), "no flagged solve is published"
        tcp = np.array(
            [
                kin.keypoint_poses(np.r_[r.root_pos_m, r.root_quat, r.joint_pos], K5)[3, :3, 3]
                for r in got
            ]
        )
        step = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
        assert step.max() <= deployment.max_step_lead_m + 0.02, (
            step
        )  # the hand never jumps towards 5 m
        last = []

        def counted():
            last.extend(beats.drain())
            return last and last[-1].info["limited"] >= h_steps - 3 and last[-1].info["held"] >= 1

        assert wait_until(counted, 5.0), last[-1].info if last else "no heartbeat"
        assert "held" in last[-1].last_error or last[-1].errors.get("ResidualError", 0) >= 1


def test_deployment_places_each_chunk_at_its_pelvis(deployment, bus_config):
    """Each chunk's targets are placed at its own pelvis (the root of the reference it was
    decoded against): a chunk that asks to stand still, decoded 3 cm further on, moves the
    reference root there; the first stands where it was decoded."""
    kin = G1Kinematics()
    poses = kin.keypoint_poses(kin.standing_configuration(), K5)
    rel = np.linalg.inv(poses[0]) @ poses
    h_steps, dt_ns = 8, 33_333_333
    pos = np.repeat(rel[None, :, :3, 3], h_steps, axis=0)
    quat = np.repeat(quat_from_mat(rel[:, :3, :3])[None], h_steps, axis=0)
    with Bus(bus_config, "policy") as bus:
        got = []
        refs = bus.subscriber(REFERENCE, callback=got.append)
        pub = bus.publisher(ACTION_CHUNK)
        time.sleep(0.5)
        shift = np.array([0.03, 0.0, 0.0])
        for k in range(2):
            t0 = now_ns() + 100_000_000
            stamps = t0 + dt_ns * np.arange(h_steps)
            pub.put(
                ActionChunk(
                    stamp_ns=now_ns(),
                    pos_m=pos,
                    quat=quat,
                    gripper_width_m=np.zeros((h_steps, 2)),
                    step_stamps_ns=stamps,
                    pelvis_pos_m=poses[0, :3, 3] + k * shift,
                    pelvis_quat=quat_from_mat(poses[0, :3, :3]),
                )
            )
            n = len(got)
            assert wait_until(
                lambda n=n, s=stamps: refs.received >= n + 2 and now_ns() > s[-1] + 100_000_000,
                10.0,
                5.0,
            )
            if k == 0:
                first = len(got)
        roots = np.array([r.root_pos_m for r in got])
        assert len(roots) >= 4 and all(r.ok for r in got)
        assert np.abs(roots[:first] - poses[0, :3, 3]).max() < 0.01, roots
        assert np.abs(roots[-1] - poses[0, :3, 3] - shift).max() < 0.01, roots


@pytest.mark.parametrize("blend", [0, 4])
def test_a_new_chunk_is_blended_into_the_one_it_replaces(blend):
    """Two chunks that disagree by 4 cm at the left TCP: with ``chunk_blend_steps`` n the
    new chunk's first n executed steps move the target (and SKR's solved TCP) there in
    n + 1 equal parts; with 0 it jumps at once."""
    from services.retarget.service import ChunkExecutor

    kin = G1Kinematics()
    poses = kin.keypoint_poses(kin.standing_configuration(), K5)
    rel = np.linalg.inv(poses[0]) @ poses
    h_steps, dt_ns, t0 = 24, 33_333_333, 10_000_000_000
    quat = np.repeat(quat_from_mat(rel[:, :3, :3])[None], h_steps, axis=0)
    shift = np.array([0.04, 0.0, 0.0])

    def chunk(start_ns: int, dx: np.ndarray) -> ActionChunk:
        pos = np.repeat(rel[None, :, :3, 3], h_steps, axis=0)
        pos[:, 3] += dx
        return ActionChunk(
            stamp_ns=start_ns,
            pos_m=pos,
            quat=quat,
            gripper_width_m=np.zeros((h_steps, 2)),
            step_stamps_ns=start_ns + dt_ns * np.arange(h_steps),
            pelvis_pos_m=poses[0, :3, 3],
            pelvis_quat=quat_from_mat(poses[0, :3, :3]),
        )

    ex = ChunkExecutor(RetargetConfig(mode="deployment", chunk_blend_steps=blend))
    tcp = []
    ex.new_chunk(chunk(t0, np.zeros(3)))
    for h in range(4):
        step = ex.due_step(t0 + h * dt_ns)
        assert step is not None and step.result is not None
    ex.new_chunk(chunk(t0 + 4 * dt_ns, shift))
    for h in range(blend + 3):
        step = ex.due_step(t0 + (4 + h) * dt_ns)
        assert step is not None and step.result is not None and step.result.ok
        tcp.append(kin.keypoint_poses(step.result.q, K5)[3, :3, 3] - poses[3, :3, 3])
    moved = np.array(tcp) @ shift / (shift @ shift)  # the fraction of the way to the new one
    expected = np.minimum(np.arange(1, blend + 4) / (blend + 1), 1.0)
    np.testing.assert_allclose(moved, expected, atol=0.07)  # the IK lags its target a little
