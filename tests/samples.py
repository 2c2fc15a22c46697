"""Valid messages, hand-written recordings and a tiny policy for the tests.

Each builder returns a message that ``decode`` accepts: a motionless human (K keypoints,
identity rotations, all valid) or a still G1 (zero joint angles, velocities and torques,
identity IMU) unless its arguments say otherwise. Arrays may be given as sequences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.g1 import NUM_JOINTS
from common.messages import (
    GripperState,
    JointCommand,
    KeypointFrame,
    Message,
    Reference,
    RobotState,
    encode,
)
from services.policy.config import PolicyConfig
from services.recorder.mcap_file import McapFile

__all__ = [
    "IDENT_QUAT",
    "TINY_POLICY",
    "grippers",
    "joint_command",
    "keypoints",
    "reference",
    "robot_state",
    "write_message",
]

#: The identity rotation, (w, x, y, z).
IDENT_QUAT = np.array([1.0, 0.0, 0.0, 0.0])

ArrayLike = float | Sequence[float] | np.ndarray

#: A diffusion policy small enough to build and run in a test (32 px images, a 3-layer CNN).
TINY_POLICY = PolicyConfig(
    image_size=32,
    cnn_channels=(8, 8, 8),
    feature_dim=16,
    down_dims=(32, 64, 128),
    step_embed_dim=16,
    inference_steps=4,
)


def keypoints(stamp_ns: int = 0, pos_m: ArrayLike = 0.0, k: int = 5) -> KeypointFrame:
    """``k`` valid keypoints with identity rotations.

    Args:
        pos_m: Their positions, (k, 3) [m], or one value for every coordinate.
    """
    return KeypointFrame(
        stamp_ns=stamp_ns,
        pos_m=np.broadcast_to(np.asarray(pos_m, float), (k, 3)).copy(),
        quat=np.tile(IDENT_QUAT, (k, 1)),
        valid=np.ones(k, bool),
    )


def grippers(stamp_ns: int = 0, width_m: Sequence[float] = (0.02, 0.04)) -> GripperState:
    """Both grippers measured, (left, right) widths [m]."""
    return GripperState(stamp_ns=stamp_ns, width_m=np.array(width_m, float), valid=np.ones(2, bool))


def reference(
    stamp_ns: int = 0,
    joint_pos: ArrayLike = 0.0,
    root_pos_m: Sequence[float] = (0.0, 0.0, 0.79),
    **fields,
) -> Reference:
    """A whole-body reference, the root upright at ``root_pos_m`` [m].

    Args:
        joint_pos: The 29 joint angles [rad], or one value for all of them.
        fields: Further :class:`Reference` fields (``residual_m``, ``seq``, ...).
    """
    return Reference(
        stamp_ns=stamp_ns,
        root_pos_m=np.array(root_pos_m, float),
        root_quat=IDENT_QUAT.copy(),
        joint_pos=np.broadcast_to(np.asarray(joint_pos, float), (NUM_JOINTS,)).copy(),
        **fields,
    )


def robot_state(stamp_ns: int = 0, q: ArrayLike = 0.0, **fields) -> RobotState:
    """A G1 at rest at joint angles ``q`` [rad] (29, or one value for all), upright IMU.

    Args:
        fields: Further :class:`RobotState` fields (``source``, ``base_pos_m``, ...).
    """
    zeros = np.zeros(NUM_JOINTS)
    return RobotState(
        stamp_ns=stamp_ns,
        q=np.broadcast_to(np.asarray(q, float), (NUM_JOINTS,)).copy(),
        dq=zeros,
        tau=zeros,
        imu_quat=IDENT_QUAT.copy(),
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
        **fields,
    )


def joint_command(
    stamp_ns: int = 0, q: ArrayLike = 0.0, kp: ArrayLike = 0.0, kd: ArrayLike = 0.0, **fields
) -> JointCommand:
    """A joint command: targets ``q`` [rad] and gains ``kp`` [N·m/rad], ``kd`` [N·m·s/rad].

    Each is 29 values or one for all joints; ``fields`` are further :class:`JointCommand`
    fields (``seq``, ``source``).
    """

    def per_joint(v: ArrayLike) -> np.ndarray:
        return np.broadcast_to(np.asarray(v, float), (NUM_JOINTS,)).copy()

    return JointCommand(
        stamp_ns=stamp_ns, q_des=per_joint(q), kp=per_joint(kp), kd=per_joint(kd), **fields
    )


def write_message(
    f: McapFile,
    key: str,
    msg: Message,
    *,
    seq: int,
    source: str,
    log_time_ns: int,
    publish_time_ns: int | None = None,
) -> None:
    """Write ``msg`` into ``f`` as the recorder would have received it on ``key``.

    Args:
        seq, source: The sender's sequence number and name (in the payload and the record).
        log_time_ns: When it was received [ns].
        publish_time_ns: When it was sent [ns]; default its stamp.
    """
    f.write(
        f.channel(key, type(msg).SCHEMA),
        encode(msg, seq=seq, source=source),
        log_time_ns=log_time_ns,
        publish_time_ns=msg.stamp_ns if publish_time_ns is None else publish_time_ns,
        sequence=seq,
    )
