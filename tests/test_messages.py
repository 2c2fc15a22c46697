"""Message round trips and rejection of malformed payloads."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from common import messages
from common.errors import (
    DecodeError,
    MessageError,
    NonFiniteError,
    QuaternionError,
    SchemaError,
    ShapeError,
)
from common.messages import SCHEMAS, decode, encode

IDENT = np.array([1.0, 0.0, 0.0, 0.0])


def samples():
    k = 5
    return [
        messages.KeypointFrame(
            stamp_ns=1,
            pos_m=np.random.rand(k, 3),
            quat=np.tile(IDENT, (k, 1)),
            valid=np.ones(k, bool),
        ),
        messages.GripperState(
            stamp_ns=2, width_m=np.array([0.05, 0.08]), valid=np.array([True, False])
        ),
        messages.CameraFrame(stamp_ns=3, side="left", data=b"\xff\xd8jpeg"),
        messages.Reference(
            stamp_ns=4,
            root_pos_m=np.array([0, 0, 0.79]),
            root_quat=IDENT,
            joint_pos=np.random.rand(29),
        ),
        messages.LowerBody(stamp_ns=5, joint_pos=np.zeros(15)),
        messages.RobotState(
            stamp_ns=6,
            q=np.zeros(29),
            dq=np.zeros(29),
            tau=np.zeros(29),
            imu_quat=IDENT,
            imu_gyro=np.zeros(3),
            imu_acc=np.array([0, 0, 9.81]),
            base_pos_m=np.array([0, 0, 0.79]),
            gripper_width_m=np.array([0.09, 0.03]),
            sim_qpos=np.zeros(40),
        ),
        messages.JointCommand(stamp_ns=7, q_des=np.zeros(29), kp=np.full(29, 40.0), kd=np.ones(29)),
        messages.ActionChunk(
            stamp_ns=8,
            pos_m=np.zeros((48, 5, 3)),
            quat=np.tile(IDENT, (48, 5, 1)),
            gripper_width_m=np.zeros((48, 2)),
            step_stamps_ns=np.arange(48) * 20_000_000 + 8,
            pelvis_pos_m=np.zeros(3),
            pelvis_quat=IDENT,
        ),
        messages.Heartbeat(
            stamp_ns=9, service="retarget", rates_hz={"keypoints": 90.0}, errors={"ShapeError": 2}
        ),
        messages.SafetyCommand(stamp_ns=10, action="estop", reason="operator"),
        messages.GripperCommand(stamp_ns=11, width_m=np.array([0.09, 0.0])),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: m.SCHEMA)
def test_round_trip(msg):
    back = decode(encode(msg))
    assert type(back) is type(msg)
    assert encode(back) == encode(msg)


def test_every_schema_is_covered():
    assert {m.SCHEMA for m in samples()} == set(SCHEMAS)


def test_arrays_travel_as_raw_bytes_dtype_shape():
    body = msgpack.unpackb(encode(samples()[3]))
    assert body["schema"] == "bifrost.Reference" and body["v"] == 1
    assert body["joint_pos"]["dtype"] == "<f8" and body["joint_pos"]["shape"] == [29]
    assert isinstance(body["joint_pos"]["data"], bytes)


def tamper(msg, **changes) -> bytes:
    body = msgpack.unpackb(encode(msg))
    body.update(changes)
    payload = msgpack.packb(body, use_bin_type=True)
    assert payload is not None
    return payload


def arr(a):
    a = np.asarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def test_nan_is_rejected():
    ref = samples()[3]
    bad = np.zeros(29)
    bad[3] = np.nan
    with pytest.raises(NonFiniteError):
        decode(tamper(ref, joint_pos=arr(bad)))
    with pytest.raises(NonFiniteError):
        messages.Reference(
            stamp_ns=1, root_pos_m=np.array([0, 0, np.inf]), root_quat=IDENT, joint_pos=np.zeros(29)
        )


def test_wrong_shape_is_rejected():
    with pytest.raises(ShapeError, match=r"expected \(29,\)"):
        decode(tamper(samples()[3], joint_pos=arr(np.zeros(28))))
    with pytest.raises(ShapeError, match="valid layouts"):
        messages.KeypointFrame(
            stamp_ns=1, pos_m=np.zeros((4, 3)), quat=np.tile(IDENT, (4, 1)), valid=np.ones(4, bool)
        )
    with pytest.raises(ShapeError):  # K must agree across fields
        messages.KeypointFrame(
            stamp_ns=1, pos_m=np.zeros((5, 3)), quat=np.tile(IDENT, (7, 1)), valid=np.ones(5, bool)
        )


def test_bytes_that_do_not_fill_the_shape_are_rejected():
    bad = arr(np.zeros(29))
    bad["data"] = bad["data"][:-8]
    with pytest.raises(ShapeError, match="do not fill"):
        decode(tamper(samples()[3], joint_pos=bad))


def test_gripper_command_rejects_nan_and_wrong_shapes():
    cmd = samples()[-1]
    with pytest.raises(NonFiniteError):
        decode(tamper(cmd, width_m=arr([np.nan, 0.05])), messages.GripperCommand)
    with pytest.raises(ShapeError, match=r"expected \(2,\)"):
        decode(tamper(cmd, width_m=arr([0.05])), messages.GripperCommand)
    with pytest.raises(ShapeError, match="required"):
        messages.GripperCommand(stamp_ns=1, width_m=None)  # pyright: ignore[reportArgumentType]  # the bad input


def test_robot_state_gripper_widths_are_optional_and_checked():
    state = samples()[5]
    without = decode(encode(dataclasses.replace(state, gripper_width_m=None)), messages.RobotState)
    assert without.gripper_width_m is None
    np.testing.assert_array_equal(decode(encode(state)).gripper_width_m, [0.09, 0.03])
    with pytest.raises(NonFiniteError):
        decode(tamper(state, gripper_width_m=arr([np.inf, 0.0])))


def test_wrong_dtype_is_rejected():
    with pytest.raises(ShapeError, match="dtype"):
        decode(tamper(samples()[3], joint_pos=arr(np.zeros(29, np.float32))))


def test_unknown_schema_and_version_are_rejected():
    with pytest.raises(SchemaError, match="known schemas"):
        decode(tamper(samples()[3], schema="bifrost.Nope"))
    with pytest.raises(SchemaError, match="version 2"):
        decode(tamper(samples()[3], v=2))
    with pytest.raises(SchemaError, match="expected bifrost.RobotState"):
        decode(encode(samples()[3]), messages.RobotState)


def test_zero_and_non_unit_quaternions_are_rejected():
    with pytest.raises(QuaternionError):
        messages.Reference(
            stamp_ns=1, root_pos_m=np.zeros(3), root_quat=np.zeros(4), joint_pos=np.zeros(29)
        )
    with pytest.raises(QuaternionError):
        decode(tamper(samples()[3], root_quat=arr([1.0, 1.0, 0.0, 0.0])))


def test_invalid_keypoints_skip_the_quaternion_check():
    quat = np.tile(IDENT, (5, 1))
    quat[2] = 0.0
    frame = messages.KeypointFrame(
        stamp_ns=1,
        pos_m=np.zeros((5, 3)),
        quat=quat,
        valid=np.array([True, True, False, True, True]),
    )
    assert not frame.valid[2]
    with pytest.raises(QuaternionError):
        messages.KeypointFrame(
            stamp_ns=1, pos_m=np.zeros((5, 3)), quat=quat, valid=np.ones(5, bool)
        )


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x00\x01garbage",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"schema": "bifrost.Reference", "v": 1}),
        msgpack.packb(
            {
                "schema": "bifrost.Reference",
                "v": 1,
                "stamp_ns": 1,
                "root_pos_m": "x",
                "root_quat": 1,
                "joint_pos": None,
            }
        ),
    ],
)
def test_garbage_raises_a_message_error(payload):
    with pytest.raises(MessageError):
        decode(payload)


def test_unknown_fields_are_rejected():
    with pytest.raises(DecodeError, match="unknown fields"):
        decode(tamper(samples()[3], extra=1))


def test_decoded_arrays_are_read_only():
    ref = decode(encode(samples()[3]))
    with pytest.raises(ValueError):
        ref.joint_pos[0] = 1.0


def test_safety_command_rejects_unknown_actions():
    with pytest.raises(ShapeError, match="valid actions: estop, rearm"):
        messages.SafetyCommand(stamp_ns=1, action="stop")
