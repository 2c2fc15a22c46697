"""The one table of bus topics: key expression, message type and QoS.

Every key lives under ``bifrost/<robot_id>/``. Services import a :class:`Topic` from
here and never spell a key or a QoS themselves.

Control topics (reference, gripper command, robot state, joint command, action chunk) are real-time
priority, express, drop-on-congestion, and their subscribers keep only the newest
sample. Recording topics are reliable and use ``BLOCK`` congestion control so that
nothing is dropped on the way to the recorder; at nominal load the transmit queue never
fills, so the publisher does not block in practice (``benchmarks/recorder_load.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

import zenoh

from common.errors import ConfigError
from common.messages import (
    ActionChunk,
    CameraFrame,
    GripperCommand,
    GripperState,
    Heartbeat,
    JointCommand,
    KeypointFrame,
    LowerBody,
    Message,
    Reference,
    RobotState,
    SafetyCommand,
)

__all__ = [
    "ACTION_CHUNK",
    "CONTROL",
    "GRIPPER",
    "GRIPPER_COMMAND",
    "HEARTBEAT",
    "INPUT",
    "JOINT_COMMAND",
    "KEYPOINTS",
    "LOWER_BODY",
    "QoS",
    "RECORDING",
    "REFERENCE",
    "ROBOT_CAMERA",
    "ROBOT_STATE",
    "TOPICS",
    "SAFETY",
    "SAFETY_QOS",
    "Topic",
    "WRIST_CAMERA",
    "alive_key",
    "prefix",
    "recorder_control_key",
    "topic_for_key",
]

M = TypeVar("M", bound=Message, covariant=True)  # the message class a Topic carries


@dataclass(frozen=True)
class QoS:
    """Zenoh publisher QoS (zenoh-python takes them keyword-only)."""

    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool
    reliability: zenoh.Reliability

    def publisher_kwargs(self) -> dict:
        return {
            "priority": self.priority,
            "congestion_control": self.congestion_control,
            "express": self.express,
            "reliability": self.reliability,
        }


CONTROL = QoS(
    zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True, zenoh.Reliability.BEST_EFFORT
)
RECORDING = QoS(
    zenoh.Priority.DATA, zenoh.CongestionControl.BLOCK, False, zenoh.Reliability.RELIABLE
)
# Operator inputs that SKR turns into references at once: reliable like a recording topic,
# but express (Zenoh batches other samples for up to 1 ms at the publisher and again at
# the router, which alone spent 2 of the 5 ms keypoint → reference budget).
INPUT = QoS(
    zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.BLOCK, True, zenoh.Reliability.RELIABLE
)
# E-stop and re-arm: the highest priority and express like control, but reliable and never
# dropped (an e-stop lost to congestion, or a re-arm overtaking it, is worse than a late one).
SAFETY_QOS = QoS(
    zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, True, zenoh.Reliability.RELIABLE
)


@dataclass(frozen=True)
class Topic(Generic[M]):
    """One stream of the bus.

    Attributes:
        name: Short name used in heartbeats, status and the recorder.
        suffix: Key below ``bifrost/<robot_id>/``; ``{field}`` placeholders are filled
            by :meth:`key` (e.g. ``capture/camera/{side}``).
        msg_type: The message class carried.
        qos: Publisher QoS.
        newest_only: Subscribers keep only the newest sample (control topics).
    """

    name: str
    suffix: str
    msg_type: type[M]
    qos: QoS
    newest_only: bool

    def key(self, robot_id: str, **fields: str) -> str:
        try:
            suffix = self.suffix.format(**fields)
        except KeyError as err:
            raise ConfigError(
                f"topic {self.name!r} needs the key field {err.args[0]!r} ({self.suffix})"
            ) from None
        return f"{prefix(robot_id)}/{suffix}"


KEYPOINTS = Topic("keypoints", "capture/keypoints", KeypointFrame, INPUT, False)
GRIPPER = Topic("gripper", "capture/gripper", GripperState, INPUT, False)
WRIST_CAMERA = Topic("wrist_camera", "capture/camera/{side}", CameraFrame, RECORDING, False)
REFERENCE = Topic("reference", "retarget/reference", Reference, CONTROL, True)
GRIPPER_COMMAND = Topic("gripper_command", "retarget/gripper", GripperCommand, CONTROL, True)
LOWER_BODY = Topic("q_low", "retarget/q_low", LowerBody, RECORDING, False)
ROBOT_STATE = Topic("robot_state", "robot/state", RobotState, CONTROL, True)
ROBOT_CAMERA = Topic("robot_camera", "robot/camera/{side}", CameraFrame, RECORDING, False)
JOINT_COMMAND = Topic("joint_command", "controller/command", JointCommand, CONTROL, True)
ACTION_CHUNK = Topic("action_chunk", "policy/action", ActionChunk, CONTROL, True)
HEARTBEAT = Topic("heartbeat", "heartbeat/{service}", Heartbeat, RECORDING, False)
SAFETY = Topic("safety", "safety/command", SafetyCommand, SAFETY_QOS, False)

TOPICS: tuple[Topic, ...] = (
    KEYPOINTS,
    GRIPPER,
    WRIST_CAMERA,
    REFERENCE,
    GRIPPER_COMMAND,
    LOWER_BODY,
    ROBOT_STATE,
    ROBOT_CAMERA,
    JOINT_COMMAND,
    ACTION_CHUNK,
    HEARTBEAT,
    SAFETY,
)


def prefix(robot_id: str) -> str:
    if not robot_id or "/" in robot_id or any(c in robot_id for c in "*$?#"):
        raise ConfigError(f"robot_id {robot_id!r} must be a non-empty key chunk without / * $ ? #")
    return f"bifrost/{robot_id}"


def alive_key(robot_id: str, service: str) -> str:
    """Liveliness token key of a service."""
    return f"{prefix(robot_id)}/alive/{service}"


def recorder_control_key(robot_id: str) -> str:
    """Key of the recorder's queryable (episode start/stop)."""
    return f"{prefix(robot_id)}/recorder/control"


def topic_for_key(robot_id: str, key: str) -> Topic | None:
    """The topic a concrete key belongs to, or None for keys outside the table."""
    base = prefix(robot_id) + "/"
    if not key.startswith(base):
        return None
    parts = key[len(base) :].split("/")
    for topic in TOPICS:
        pattern = topic.suffix.split("/")
        if len(pattern) == len(parts) and all(
            p.startswith("{") or p == s for p, s in zip(pattern, parts, strict=True)
        ):
            return topic
    return None
