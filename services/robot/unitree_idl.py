"""Unitree DDS types of the G1 (``unitree_hg``) and of its RPC services (``unitree_api``).

Declared with ``cyclonedds.idl`` dataclasses field for field as unitree_sdk2_python
declares them (``unitree_sdk2py/idl/unitree_hg/msg/dds_/_LowCmd_.py`` and siblings,
``unitree_sdk2py/idl/unitree_api/msg/dds_/_Request_.py`` and siblings): same type names
(``unitree_hg::msg::dds_::LowCmd_`` on the wire), same member order and types, all
``@final``, so the CDR bytes match the robot's. The PyPI ``unitree-sdk2`` package is not
used (1.0.1 is broken as published).

Also here: the CRC32 the G1 checks on every LowCmd, computed as unitree_sdk2_python's
``utils/crc.py`` does for ``unitree_hg.msg.dds_.LowCmd_``.

Importing this module needs ``cyclonedds`` (``deploy/install_cyclonedds.sh``).
"""

# No `from __future__ import annotations`: cyclonedds resolves the member types at run time.
# cyclonedds' types.array/sequence are Annotated Sequences at run time, which pyright reads
# as instances of the marker classes (cyclonedds ships a plugin for mypy, none for pyright):
# the list values and the iteration of those fields cannot be checked here.
# pyright: reportArgumentType=false, reportAssignmentType=false, reportGeneralTypeIssues=false

import struct
import zlib
from dataclasses import dataclass, field

import cyclonedds.idl as idl
import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as types

__all__ = [
    "HG_NUM_MOTORS",
    "IMUState_",
    "LowCmd_",
    "LowState_",
    "MotorCmd_",
    "MotorState_",
    "Request_",
    "RequestHeader_",
    "RequestIdentity_",
    "RequestLease_",
    "RequestPolicy_",
    "Response_",
    "ResponseHeader_",
    "ResponseStatus_",
    "crc32_mpeg2",
    "default_lowcmd",
    "default_lowstate",
    "lowcmd_crc",
    "pack_lowcmd",
]

#: Motor slots in every unitree_hg LowCmd/LowState (the 29-DoF G1 uses the first 29).
HG_NUM_MOTORS = 35


# ---------------------------------------------------------------------------- unitree_hg


@dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorCmd_(idl.IdlStruct, typename="unitree_hg.msg.dds_.MotorCmd_"):
    mode: types.uint8
    q: types.float32
    dq: types.float32
    tau: types.float32
    kp: types.float32
    kd: types.float32
    reserve: types.uint32


@dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.MotorState_"):
    mode: types.uint8
    q: types.float32
    dq: types.float32
    ddq: types.float32
    tau_est: types.float32
    temperature: types.array[types.int16, 2]
    vol: types.float32
    sensor: types.array[types.uint32, 2]
    motorstate: types.uint32
    reserve: types.array[types.uint32, 4]


@dataclass
@annotate.final
@annotate.autoid("sequential")
class IMUState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.IMUState_"):
    quaternion: types.array[types.float32, 4]  # (w, x, y, z)
    gyroscope: types.array[types.float32, 3]
    accelerometer: types.array[types.float32, 3]
    rpy: types.array[types.float32, 3]
    temperature: types.int16


@dataclass
@annotate.final
@annotate.autoid("sequential")
class LowCmd_(idl.IdlStruct, typename="unitree_hg.msg.dds_.LowCmd_"):
    mode_pr: types.uint8
    mode_machine: types.uint8
    motor_cmd: types.array[MotorCmd_, HG_NUM_MOTORS]
    reserve: types.array[types.uint32, 4]
    crc: types.uint32


@dataclass
@annotate.final
@annotate.autoid("sequential")
class LowState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.LowState_"):
    version: types.array[types.uint32, 2]
    mode_pr: types.uint8
    mode_machine: types.uint8
    tick: types.uint32
    imu_state: IMUState_
    motor_state: types.array[MotorState_, HG_NUM_MOTORS]
    wireless_remote: types.array[types.uint8, 40]
    reserve: types.array[types.uint32, 4]
    crc: types.uint32


def default_lowcmd() -> LowCmd_:
    """An all-zero LowCmd (as ``unitree_sdk2py.idl.default.unitree_hg_msg_dds__LowCmd_``)."""
    return LowCmd_(
        mode_pr=0,
        mode_machine=0,
        motor_cmd=[
            MotorCmd_(mode=0, q=0.0, dq=0.0, tau=0.0, kp=0.0, kd=0.0, reserve=0)
            for _ in range(HG_NUM_MOTORS)
        ],
        reserve=[0, 0, 0, 0],
        crc=0,
    )


def default_lowstate() -> LowState_:
    """An all-zero LowState with an identity IMU quaternion (for tests and fakes)."""
    return LowState_(
        version=[0, 0],
        mode_pr=0,
        mode_machine=0,
        tick=0,
        imu_state=IMUState_(
            quaternion=[1.0, 0.0, 0.0, 0.0],
            gyroscope=[0.0] * 3,
            accelerometer=[0.0] * 3,
            rpy=[0.0] * 3,
            temperature=0,
        ),
        motor_state=[
            MotorState_(
                mode=0,
                q=0.0,
                dq=0.0,
                ddq=0.0,
                tau_est=0.0,
                temperature=[0, 0],
                vol=0.0,
                sensor=[0, 0],
                motorstate=0,
                reserve=[0, 0, 0, 0],
            )
            for _ in range(HG_NUM_MOTORS)
        ],
        wireless_remote=[0] * 40,
        reserve=[0, 0, 0, 0],
        crc=0,
    )


# ---------------------------------------------------------------------------- CRC32

# The C struct layout the SDK's CRC runs over: 4-byte aligned, little-endian. 1004 bytes:
# mode_pr, mode_machine, 2 pad; 35 x (mode, 3 pad, q, dq, tau, kp, kd, reserve); reserve[4], crc.
_HG_LOWCMD_FMT = "<2B2x" + "B3x5fI" * HG_NUM_MOTORS + "5I"
_HG_LOWCMD_SIZE = struct.calcsize(_HG_LOWCMD_FMT)
assert _HG_LOWCMD_SIZE == 1004

_BITREV = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def _reflect32(x: int) -> int:
    return int(f"{x:032b}"[::-1], 2)


def crc32_mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, no final xor).

    Computed with zlib's reflected CRC-32 on bit-reversed bytes: reflecting input, state
    and output turns one algorithm into the other, and zlib's final xor undoes its init.
    """
    return _reflect32(~zlib.crc32(data.translate(_BITREV)) & 0xFFFFFFFF)


def pack_lowcmd(cmd: LowCmd_) -> bytes:
    """The 1004-byte C layout of a unitree_hg LowCmd that the CRC is computed over."""
    values: list = [cmd.mode_pr, cmd.mode_machine]
    for m in cmd.motor_cmd:
        values += (m.mode, m.q, m.dq, m.tau, m.kp, m.kd, m.reserve)
    values += list(cmd.reserve)
    values.append(cmd.crc)
    return struct.pack(_HG_LOWCMD_FMT, *values)


def lowcmd_crc(cmd: LowCmd_) -> int:
    """The ``crc`` field the G1 expects in ``cmd`` (its own ``crc`` field is ignored).

    As unitree_sdk2_python: the packed struct is read as little-endian 32-bit words, all
    but the last (the crc itself); each word is fed to the CRC most significant bit first,
    i.e. CRC-32/MPEG-2 over the words' big-endian bytes.
    """
    packed = pack_lowcmd(cmd)
    words = struct.unpack(f"<{_HG_LOWCMD_SIZE // 4}I", packed)[:-1]
    return crc32_mpeg2(struct.pack(f">{len(words)}I", *words))


# ---------------------------------------------------------------------------- unitree_api (RPC)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestIdentity_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestIdentity_"):
    id: types.int64
    api_id: types.int64


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestLease_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestLease_"):
    id: types.int64


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestPolicy_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestPolicy_"):
    priority: types.int32
    noreply: bool


@dataclass
@annotate.final
@annotate.autoid("sequential")
class RequestHeader_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestHeader_"):
    identity: RequestIdentity_
    lease: RequestLease_
    policy: RequestPolicy_


@dataclass
@annotate.final
@annotate.autoid("sequential")
class Request_(idl.IdlStruct, typename="unitree_api.msg.dds_.Request_"):
    header: RequestHeader_
    parameter: str
    binary: types.sequence[types.uint8] = field(default_factory=list)


@dataclass
@annotate.final
@annotate.autoid("sequential")
class ResponseStatus_(idl.IdlStruct, typename="unitree_api.msg.dds_.ResponseStatus_"):
    code: types.int32


@dataclass
@annotate.final
@annotate.autoid("sequential")
class ResponseHeader_(idl.IdlStruct, typename="unitree_api.msg.dds_.ResponseHeader_"):
    identity: RequestIdentity_
    status: ResponseStatus_


@dataclass
@annotate.final
@annotate.autoid("sequential")
class Response_(idl.IdlStruct, typename="unitree_api.msg.dds_.Response_"):
    header: ResponseHeader_
    data: str
    binary: types.sequence[types.uint8] = field(default_factory=list)
