"""PICO → bifrost conversion against hand-computed cases; no SDK needed."""

from __future__ import annotations

import numpy as np
import pytest

from common.g1 import K5, K7
from services.capture.pico_convert import (
    HEADSET_TO_WORLD,
    SMPL_JOINTS,
    PicoCalibration,
    PicoGate,
    PicoSample,
    keypoints_from_sample,
    pose_to_world,
)
from services.capture.source import NoDeviceError, StaleSampleError

S = np.sqrt(0.5)
IDENT = [0.0, 0.0, 0.0, 1.0]  # SDK order qx qy qz qw


def raw(pos, q_xyzw=IDENT):
    return np.array([*pos, *q_xyzw], dtype=float)


def test_axes_map_right_up_back_to_minus_y_z_minus_x():
    assert np.allclose(HEADSET_TO_WORLD @ [1, 0, 0], [0, -1, 0])  # right → −y (y is left)
    assert np.allclose(HEADSET_TO_WORLD @ [0, 1, 0], [0, 0, 1])  # up → z
    assert np.allclose(HEADSET_TO_WORLD @ [0, 0, 1], [-1, 0, 0])  # back → −x
    assert np.isclose(np.linalg.det(HEADSET_TO_WORLD), 1.0)


def test_position_by_hand():
    # 1 m right, 2 m up, 3 m back of the start, origin 0.5 m above the floor.
    pos, quat = pose_to_world(raw([1.0, 2.0, 3.0]), origin_height_m=0.5)
    assert np.allclose(pos, [-3.0, -1.0, 2.5])
    assert np.allclose(quat, [1, 0, 0, 0])


def test_yaw_left_by_hand():
    # +90° about the headset's up axis turns the view from −z_h (forward) to −x_h (left):
    # in bifrost that is +90° about z: (w, x, y, z) = (√½, 0, 0, √½).
    _, quat = pose_to_world(raw([0, 0, 0.1], [0.0, S, 0.0, S]))
    assert np.allclose(quat, [S, 0, 0, S])


def test_pitch_up_by_hand():
    # +90° about the headset's x (right) tilts forward up; about bifrost's −y: (√½, 0, −√½, 0).
    _, quat = pose_to_world(raw([0, 0, 0.1], [S, 0.0, 0.0, S]))
    assert np.allclose(quat, [S, 0, -S, 0])


def test_roll_by_hand():
    # +90° about the headset's back axis (z_h) is −90° about bifrost's forward x.
    _, quat = pose_to_world(raw([0, 0, 0.1], [0.0, 0.0, S, S]))
    assert np.allclose(quat, [S, -S, 0, 0])


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(7),
        raw([0, 0, 0], [0, 0, 0, 0]),
        raw([1, 1, 1], [0, 0, 0, 0.5]),
        raw([np.nan, 0, 0]),
    ],
)
def test_zero_or_invalid_pose_is_no_device(bad):
    with pytest.raises(NoDeviceError, match="no device"):
        pose_to_world(bad)


def body(pelvis=(0.0, 0.95, 0.0)):
    b = np.zeros((24, 7))
    b[:, 6] = 1.0
    b[SMPL_JOINTS["pelvis"], :3] = pelvis
    b[SMPL_JOINTS["left_foot"], :3] = (-0.1, 0.05, -0.05)  # left is −x_h
    b[SMPL_JOINTS["right_foot"], :3] = (0.1, 0.05, -0.05)
    b[SMPL_JOINTS["left_knee"], :3] = (-0.1, 0.5, -0.1)
    b[SMPL_JOINTS["right_knee"], :3] = (0.1, 0.5, -0.1)
    return b


def sample(ts=1, left=None, right=None, b: str | None = "default"):
    return PicoSample(
        left_controller=raw([-0.2, 1.1, -0.4]) if left is None else left,
        right_controller=raw([0.2, 1.1, -0.4]) if right is None else right,
        body=body() if isinstance(b, str) else b,
        timestamp_ns=ts,
    )


def test_keypoints_by_hand_k5_and_k7():
    calib = PicoCalibration(origin_height_m=0.0, tcp_offset_m=(0.1, 0.0, 0.0))
    pos, quat = keypoints_from_sample(sample(), 5, calib)
    assert pos.shape == (len(K5), 3) and np.allclose(quat, [1, 0, 0, 0])
    assert np.allclose(pos[0], [0.0, 0.0, 0.95])  # pelvis
    assert np.allclose(pos[1], [0.05, 0.1, 0.05])  # left foot: forward 5 cm, left 10 cm
    assert np.allclose(pos[2], [0.05, -0.1, 0.05])
    assert np.allclose(pos[3], [0.4 + 0.1, 0.2, 1.1])  # left TCP: controller + 10 cm forward
    assert np.allclose(pos[4], [0.5, -0.2, 1.1])
    pos7, _ = keypoints_from_sample(sample(), 7, calib)
    assert pos7.shape == (len(K7), 3)
    assert np.allclose(pos7[5], [0.1, 0.1, 0.5]) and np.allclose(pos7[6], [0.1, -0.1, 0.5])


def test_tcp_offset_turns_with_the_controller():
    # Controller yawed +90° (left): the 10 cm forward mount offset points to +y.
    left = raw([0, 1.0, 0], [0.0, S, 0.0, S])
    pos, _ = keypoints_from_sample(
        sample(left=left), 5, PicoCalibration(tcp_offset_m=(0.1, 0.0, 0.0))
    )
    assert np.allclose(pos[3], [0.0, 0.1, 1.0])


def test_all_zero_stream_yields_no_device_never_keypoints():
    gate = PicoGate(5)
    zeros = PicoSample(np.zeros(7), np.zeros(7), np.zeros((24, 7)), 0)
    for ts in range(0, 50):
        with pytest.raises(NoDeviceError, match="no device"):
            gate.process(PicoSample(np.zeros(7), np.zeros(7), np.zeros((24, 7)), ts), now_ns=10**9)
    with pytest.raises(NoDeviceError):
        gate.process(zeros, now_ns=10**9)
    # One controller lost mid-stream, or no body data: no device, nothing emitted.
    with pytest.raises(NoDeviceError, match="right controller"):
        gate.process(sample(ts=5, right=np.zeros(7)), now_ns=10**9)
    with pytest.raises(NoDeviceError, match="body tracking"):
        gate.process(sample(ts=6, b=None), now_ns=10**9)


def test_stale_timestamps_are_rejected():
    gate = PicoGate(5, max_age_s=0.1)
    now = 1_700_000_000 * 10**9
    pos, quat, stamp = gate.process(sample(ts=now - 10**6), now)
    assert stamp == now - 10**6
    with pytest.raises(StaleSampleError, match="did not advance"):
        gate.process(sample(ts=now - 10**6), now + 10**7)
    with pytest.raises(StaleSampleError, match="ms old"):
        gate.process(sample(ts=now + 10**6), now + 5 * 10**8)
    # An SDK on another clock (monotonic since boot) is stamped on arrival.
    other = PicoGate(5)
    assert other.process(sample(ts=12345), now)[2] == now
