"""The retarget service on a real Zenoh bus: references out, bad input flagged, never fatal."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.bus import Bus
from common.g1 import K5
from common.geometry import quat_from_mat
from common.kinematics import G1Kinematics
from common.messages import KeypointFrame, now_ns
from common.topics import HEARTBEAT, KEYPOINTS, LOWER_BODY, REFERENCE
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
    return KeypointFrame(stamp_ns=now_ns(), pos_m=pos, quat=quat,
                         valid=np.ones(len(pos), bool) if valid is None else valid)


@pytest.fixture
def service(bus_config):
    stop = threading.Event()
    thread = threading.Thread(target=run, args=(RetargetConfig(bus=bus_config, heartbeat_period_s=0.1), stop))
    thread.start()
    yield thread
    stop.set()
    thread.join(timeout=10)
    assert not thread.is_alive()


def wait_for(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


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
        assert wait_for(lambda: lows.received >= 20)
        ref = refs.latest(max_age_s=2.0)
        assert ref.stamp_ns == sent[-1].stamp_ns
        assert ref.root_pos_m[2] == pytest.approx(pos[0, 2], abs=0.01)
        assert np.max(ref.residual_m) < 0.005
        q_low = lows.drain()[-1].joint_pos
        np.testing.assert_allclose(q_low, ref.joint_pos[:15])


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
        assert wait_for(lambda: refs.received == 1)

        expected = {"UnreachableKeypointError", "MissingKeypointError", "NonFiniteError", "QuaternionError"}
        last = []

        def flagged():
            last.extend(beats.drain())
            return last and expected <= set(last[-1].errors) and last[-1].last_error
        assert wait_for(flagged), last[-1].errors if last else "no heartbeat"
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
        assert wait_for(lambda: refs.received == 1)
        ref = refs.latest(max_age_s=2.0)
        assert not ref.ok and ref.residual_m[3] > 0.05
        last = []
        assert wait_for(lambda: last.extend(beats.drain()) or (last and "ResidualError" in last[-1].errors))
        assert "left_tcp" in last[-1].last_error
