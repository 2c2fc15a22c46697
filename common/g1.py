"""Unitree G1 (29 DoF) description: joints in Unitree SDK order, limits, keypoint frames.

The constants here are checked against the compiled mjlab model in
``tests/test_g1.py``; the actuator facts (effort limits, reflected rotor inertia
used as joint armature) are those of mjlab's ``g1_constants.py`` in the same wheel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from common.errors import FrameError

__all__ = [
    "ARMATURE",
    "DEFAULT_JOINT_POS",
    "EFFORT_LIMIT",
    "JOINT_NAMES",
    "K5",
    "K7",
    "Keypoint",
    "KeypointFrames",
    "LOWER_BODY_INDICES",
    "NUM_JOINTS",
    "POS_LOWER",
    "POS_UPPER",
    "VELOCITY_LIMIT",
    "joint_index",
    "layout",
]

JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
NUM_JOINTS = len(JOINT_NAMES)

#: q_low of the paper: 12 leg joints and 3 waist joints, indices into JOINT_NAMES.
LOWER_BODY_INDICES: tuple[int, ...] = tuple(range(15))

# Position limits [rad] from the MJCF, SDK order.
POS_LOWER = np.array(
    [
        -2.5307,
        -0.5236,
        -2.7576,
        -0.087267,
        -0.87267,
        -0.2618,
        -2.5307,
        -2.9671,
        -2.7576,
        -0.087267,
        -0.87267,
        -0.2618,
        -2.618,
        -0.52,
        -0.52,
        -3.0892,
        -1.5882,
        -2.618,
        -1.0472,
        -1.97222,
        -1.61443,
        -1.61443,
        -3.0892,
        -2.2515,
        -2.618,
        -1.0472,
        -1.97222,
        -1.61443,
        -1.61443,
    ]
)
POS_UPPER = np.array(
    [
        2.8798,
        2.9671,
        2.7576,
        2.8798,
        0.5236,
        0.2618,
        2.8798,
        0.5236,
        2.7576,
        2.8798,
        0.5236,
        0.2618,
        2.618,
        0.52,
        0.52,
        2.6704,
        2.2515,
        2.618,
        2.0944,
        1.97222,
        1.61443,
        1.61443,
        2.6704,
        1.5882,
        2.618,
        2.0944,
        1.97222,
        1.61443,
        1.61443,
    ]
)
POS_LOWER.setflags(write=False)
POS_UPPER.setflags(write=False)

#: TWIST2's default pose, SDK order [rad]: q0 of its action q_des = q0 + 0.5 · clip(a, −10, 10),
#: the simulator's start pose and the standby's standing legs. Each leg (hip pitch, roll, yaw,
#: knee, ankle pitch, roll) −0.2, 0, 0, 0.4, −0.2, 0; the waist 0; each arm (shoulder pitch,
#: roll, yaw, elbow, wrist roll, pitch, yaw) 0, ±0.4, 0, 1.2, 0, 0, 0.
DEFAULT_JOINT_POS = np.array(
    [-0.2, 0.0, 0.0, 0.4, -0.2, 0.0] * 2
    + [0.0] * 3
    + [0.0, 0.4, 0.0, 1.2, 0.0, 0.0, 0.0]
    + [0.0, -0.4, 0.0, 1.2, 0.0, 0.0, 0.0]
)
DEFAULT_JOINT_POS.setflags(write=False)


def _reflected_inertia(
    rotor: tuple[float, float, float], gear: tuple[float, float, float]
) -> float:
    """Reflected inertia of a two-stage planetary gearbox [kg m^2] (mjlab's formula)."""
    return rotor[0] * (gear[1] * gear[2]) ** 2 + rotor[1] * gear[2] ** 2 + rotor[2]


# Motor families of the G1: (armature [kg m^2], effort limit [N m], velocity limit [rad/s]).
_M5020 = (
    _reflected_inertia((0.139e-4, 0.017e-4, 0.169e-4), (1, 1 + 46 / 18, 1 + 56 / 16)),
    25.0,
    37.0,
)
_M7520_14 = (_reflected_inertia((0.489e-4, 0.098e-4, 0.533e-4), (1, 4.5, 1 + 48 / 22)), 88.0, 32.0)
_M7520_22 = (_reflected_inertia((0.489e-4, 0.109e-4, 0.738e-4), (1, 4.5, 5)), 139.0, 20.0)
_M4010 = (_reflected_inertia((0.068e-4, 0.0, 0.0), (1, 5, 5)), 5.0, 22.0)
# Waist pitch/roll and ankles are 4-bar linkages driven by two 5020 motors (mjlab doubles
# armature and effort at the nominal configuration).
_LINKAGE = (2 * _M5020[0], 2 * _M5020[1], _M5020[2])


def _motor(name: str) -> tuple[float, float, float]:
    if "ankle" in name or name in ("waist_pitch_joint", "waist_roll_joint"):
        return _LINKAGE
    if "hip_roll" in name or "knee" in name:
        return _M7520_22
    if "hip_pitch" in name or "hip_yaw" in name or name == "waist_yaw_joint":
        return _M7520_14
    if "wrist_pitch" in name or "wrist_yaw" in name:
        return _M4010
    return _M5020  # shoulders, elbows, wrist roll


ARMATURE = np.array([_motor(n)[0] for n in JOINT_NAMES])
EFFORT_LIMIT = np.array([_motor(n)[1] for n in JOINT_NAMES])
VELOCITY_LIMIT = np.array([_motor(n)[2] for n in JOINT_NAMES])
for _a in (ARMATURE, EFFORT_LIMIT, VELOCITY_LIMIT):
    _a.setflags(write=False)


def joint_index(name: str) -> int:
    """Index of a joint in SDK order; raises FrameError listing the valid names."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise FrameError(
            f"joint {name!r} does not exist; available joints: {', '.join(JOINT_NAMES)}"
        ) from None


class Keypoint(StrEnum):
    """The semantic keypoints of the paper (eq. keypoint_layout)."""

    PELVIS = "pelvis"
    LEFT_FOOT = "left_foot"
    RIGHT_FOOT = "right_foot"
    LEFT_TCP = "left_tcp"
    RIGHT_TCP = "right_tcp"
    LEFT_KNEE = "left_knee"
    RIGHT_KNEE = "right_knee"


K5: tuple[Keypoint, ...] = (
    Keypoint.PELVIS,
    Keypoint.LEFT_FOOT,
    Keypoint.RIGHT_FOOT,
    Keypoint.LEFT_TCP,
    Keypoint.RIGHT_TCP,
)
K7: tuple[Keypoint, ...] = K5 + (Keypoint.LEFT_KNEE, Keypoint.RIGHT_KNEE)


def layout(num_keypoints: int) -> tuple[Keypoint, ...]:
    """The keypoint layout with ``num_keypoints`` entries (5 or 7)."""
    if num_keypoints == 5:
        return K5
    if num_keypoints == 7:
        return K7
    raise FrameError(
        f"no keypoint layout with {num_keypoints} keypoints; valid layouts: 5 (K5), 7 (K7)"
    )


@dataclass(frozen=True)
class KeypointFrames:
    """Where each keypoint sits on the robot: a parent frame in the MJCF and an offset.

    Attributes:
        parent: MJCF frame (body or site) each keypoint is attached to.
        offset_m: Translation of the keypoint in its parent frame [m]. The TCP default
            puts it 0.05 m beyond the palm site, between the fingers of a parallel gripper.
    """

    parent: dict[Keypoint, str] = field(
        default_factory=lambda: {
            Keypoint.PELVIS: "pelvis",
            Keypoint.LEFT_FOOT: "left_foot",
            Keypoint.RIGHT_FOOT: "right_foot",
            Keypoint.LEFT_TCP: "left_palm",
            Keypoint.RIGHT_TCP: "right_palm",
            Keypoint.LEFT_KNEE: "left_knee_link",
            Keypoint.RIGHT_KNEE: "right_knee_link",
        }
    )
    offset_m: dict[Keypoint, tuple[float, float, float]] = field(
        default_factory=lambda: {
            Keypoint.LEFT_TCP: (0.05, 0.0, 0.0),
            Keypoint.RIGHT_TCP: (0.05, 0.0, 0.0),
        }
    )

    def offset(self, kp: Keypoint) -> np.ndarray:
        return np.asarray(self.offset_m.get(kp, (0.0, 0.0, 0.0)), dtype=float)
