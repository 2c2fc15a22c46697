"""PICO (XRoboToolkit) samples → bifrost keypoints: the pure part, testable without the SDK.

Frames. The XRoboToolkit SDK (``xrobotoolkit_sdk``) reports poses in the headset's
tracking frame: X right, Y up, Z back (towards the operator; forward is −Z), origin where
the headset was at start, as ``[x, y, z, qx, qy, qz, qw]`` [m] (scalar last). bifrost's
world (the robot's) is X forward, Y left, Z up, on the floor. World coordinates from
headset coordinates, ``C`` = :data:`HEADSET_TO_WORLD`::

        ⎡ x_w ⎤   ⎡  0  0 −1 ⎤ ⎡ x_h ⎤     forward = −back
        ⎢ y_w ⎥ = ⎢ −1  0  0 ⎥ ⎢ y_h ⎥     left    = −right
        ⎣ z_w ⎦   ⎣  0  1  0 ⎦ ⎣ z_h ⎦     up      =  up

(a rotation, det C = +1), and:

- positions: ``p_w = C p_h + (0, 0, origin_height_m)``;
- orientations: ``R_w = C R_h Cᵀ``, so a device whose axes are the headset's (pointing
  forward, −z_h) has the identity orientation in bifrost (pointing forward, +x).

Keypoints. TCPs come from the controllers (one is mounted on each UMI gripper) plus the
calibrated mount offset, expressed in the controller's bifrost-convention frame. Pelvis,
feet and (K7) knees come from the SMPL body joints of the body-tracking stream.

Validity. The SDK returns all zeros while a device is disconnected: such a pose (or any
non-finite one, or one whose quaternion is not near unit norm) raises
:class:`~services.capture.source.NoDeviceError`; a timestamp that does not advance
raises :class:`~services.capture.source.StaleSampleError`. Neither ever becomes a
KeypointFrame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.g1 import Keypoint, layout
from common.geometry import mat_from_quat, quat_from_mat
from services.capture.source import NoDeviceError, StaleSampleError

__all__ = [
    "HEADSET_TO_WORLD",
    "PicoCalibration",
    "PicoGate",
    "PicoSample",
    "SMPL_JOINTS",
    "keypoints_from_sample",
    "pose_to_world",
]

HEADSET_TO_WORLD = np.array(
    [
        [0.0, 0.0, -1.0],  # x_world (forward) = −z_headset
        [-1.0, 0.0, 0.0],  # y_world (left)    = −x_headset
        [0.0, 1.0, 0.0],  # z_world (up)      = +y_headset
    ]
)
HEADSET_TO_WORLD.setflags(write=False)

#: SMPL body joints of XRoboToolkit's 24-joint body stream (index by name).
SMPL_JOINTS = {
    "pelvis": 0,
    "left_hip": 1,
    "right_hip": 2,
    "spine1": 3,
    "left_knee": 4,
    "right_knee": 5,
    "spine2": 6,
    "left_ankle": 7,
    "right_ankle": 8,
    "spine3": 9,
    "left_foot": 10,
    "right_foot": 11,
    "neck": 12,
    "left_collar": 13,
    "right_collar": 14,
    "head": 15,
    "left_shoulder": 16,
    "right_shoulder": 17,
    "left_elbow": 18,
    "right_elbow": 19,
    "left_wrist": 20,
    "right_wrist": 21,
    "left_hand": 22,
    "right_hand": 23,
}
QUAT_NORM_TOL = 0.05


@dataclass(frozen=True)
class PicoCalibration:
    """Calibration of the VR–UMI rig.

    Attributes:
        origin_height_m: Height of the headset frame's origin above the floor [m].
        tcp_offset_m: TCP position in the controller frame (bifrost convention: x
            forward along the gripper, z up) [m], the gripper mount offset.
        foot_joint: SMPL joint used for the foot keypoints: ``foot`` or ``ankle``.
    """

    origin_height_m: float = 0.0
    tcp_offset_m: tuple[float, float, float] = (0.12, 0.0, -0.04)
    foot_joint: str = "foot"


@dataclass(frozen=True)
class PicoSample:
    """One raw read of the SDK (what ``xrobotoolkit_sdk`` returns, unconverted).

    Attributes:
        left_controller: ``[x, y, z, qx, qy, qz, qw]`` in the headset frame.
        right_controller: likewise.
        body: 24×7 SMPL joint poses in the headset frame, or None when body tracking is off.
        timestamp_ns: The SDK's timestamp of this data.
    """

    left_controller: np.ndarray
    right_controller: np.ndarray
    body: np.ndarray | None
    timestamp_ns: int


def pose_to_world(
    raw: np.ndarray, origin_height_m: float = 0.0, what: str = "pose"
) -> tuple[np.ndarray, np.ndarray]:
    """World position [m] and (w, x, y, z) quaternion of one SDK pose.

    Raises:
        NoDeviceError: all zeros (disconnected), non-finite, or not a unit quaternion.
    """
    raw = np.asarray(raw, dtype=float).reshape(-1)
    if raw.shape != (7,):
        raise NoDeviceError(f"{what}: expected 7 values [x y z qx qy qz qw], got {raw.size}")
    if not np.all(np.isfinite(raw)):
        raise NoDeviceError(f"{what} holds NaN or inf: no device")
    if not np.any(raw):
        raise NoDeviceError(f"{what} is all zeros: no device (is the PICO connected and tracking?)")
    q_h = np.array([raw[6], raw[3], raw[4], raw[5]])
    norm = float(np.linalg.norm(q_h))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise NoDeviceError(f"{what} quaternion has norm {norm:.3f}: no device")
    pos = HEADSET_TO_WORLD @ raw[:3] + np.array([0.0, 0.0, origin_height_m])
    rot = HEADSET_TO_WORLD @ mat_from_quat(q_h / norm) @ HEADSET_TO_WORLD.T
    quat = quat_from_mat(rot)
    if quat[0] < 0:
        quat = -quat
    return pos, quat


def keypoints_from_sample(
    sample: PicoSample, num_keypoints: int, calib: PicoCalibration = PicoCalibration()
) -> tuple[np.ndarray, np.ndarray]:
    """(K×3 positions [m], K×4 wxyz quaternions) in the bifrost world frame.

    Raises:
        NoDeviceError: a controller or the body stream is missing or all zeros.
    """
    if sample.body is None:
        raise NoDeviceError("body tracking data is not available: no device (are the trackers on?)")
    body = np.asarray(sample.body, dtype=float)
    if body.shape != (24, 7):
        raise NoDeviceError(f"body stream has shape {body.shape}, expected (24, 7)")
    h = calib.origin_height_m
    if calib.foot_joint not in ("foot", "ankle"):
        raise ValueError(f"foot_joint {calib.foot_joint!r} is not valid; valid: foot, ankle")
    frames: dict[Keypoint, tuple[np.ndarray, np.ndarray]] = {}
    offset = np.asarray(calib.tcp_offset_m, dtype=float)
    for kp, raw, name in (
        (Keypoint.LEFT_TCP, sample.left_controller, "left controller"),
        (Keypoint.RIGHT_TCP, sample.right_controller, "right controller"),
    ):
        pos, quat = pose_to_world(raw, h, name)
        frames[kp] = (pos + mat_from_quat(quat) @ offset, quat)
    joints = {
        Keypoint.PELVIS: "pelvis",
        Keypoint.LEFT_FOOT: f"left_{calib.foot_joint}",
        Keypoint.RIGHT_FOOT: f"right_{calib.foot_joint}",
        Keypoint.LEFT_KNEE: "left_knee",
        Keypoint.RIGHT_KNEE: "right_knee",
    }
    kps = layout(num_keypoints)
    for kp, joint in joints.items():
        if kp in kps:
            frames[kp] = pose_to_world(body[SMPL_JOINTS[joint]], h, f"body joint {joint}")
    pos = np.array([frames[k][0] for k in kps])
    quat = np.array([frames[k][1] for k in kps])
    return pos, quat


@dataclass
class PicoGate:
    """Turns a stream of samples into keypoints, rejecting zeros and stale timestamps.

    Attributes:
        max_age_s: A sample whose timestamp is older than this against the wall clock
            (when the SDK stamps on the wall clock) is stale [s].
    """

    num_keypoints: int = 5
    calib: PicoCalibration = field(default_factory=PicoCalibration)
    max_age_s: float = 0.1
    last_timestamp_ns: int = -1

    def process(self, sample: PicoSample, now_ns: int) -> tuple[np.ndarray, np.ndarray, int]:
        """(positions, quaternions, stamp_ns) of a good sample.

        Raises:
            NoDeviceError: zeros / missing body (see :func:`keypoints_from_sample`).
            StaleSampleError: the timestamp did not advance, or is too old.
        """
        # Zeros first: a disconnected device reads "no device", whatever its timestamp.
        pos, quat = keypoints_from_sample(sample, self.num_keypoints, self.calib)
        ts = int(sample.timestamp_ns)
        if ts <= 0:
            raise NoDeviceError(f"SDK timestamp is {ts}: no device")
        if ts <= self.last_timestamp_ns:
            raise StaleSampleError(
                f"SDK timestamp {ts} did not advance (last {self.last_timestamp_ns}): stale sample"
            )
        same_clock = abs(now_ns - ts) < 3600 * 10**9
        if same_clock and (now_ns - ts) * 1e-9 > self.max_age_s:
            raise StaleSampleError(
                f"sample is {(now_ns - ts) * 1e-6:.0f} ms old (max {self.max_age_s * 1e3:.0f} ms)"
            )
        self.last_timestamp_ns = ts
        return pos, quat, ts if same_clock else now_ns
