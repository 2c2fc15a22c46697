"""The newest reference window on the 50 Hz grid, and the velocities a tracker needs.

SKR publishes poses only (root position, root orientation, 29 joints). TWIST2's "mimic"
observation wants the reference root's linear velocity and yaw rate as well; they come
from finite differences over the window of the last few references (backward
differences, spanning ``span`` samples to keep the noise of per-frame IK down), clipped
to the bounds of :class:`ReferenceLimits`: a reference that jumps (a glitch that got
through, a re-calibration) must not hand the tracker a root velocity of metres per
second. The same limits bound the references' stamps against the receiver's clock
(checked by the controller core before a reference enters the window).
"""

from __future__ import annotations

import collections
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.bounds import NonNegative, check_bounds
from common.errors import BifrostError, ForeignSourceError, OutOfOrderError
from common.geometry import mat_from_quat, quat_conj, quat_mul
from common.messages import Message, Reference, RobotState, check_stamp_window, now_ns

__all__ = [
    "ReferenceLimits",
    "StateGate",
    "ReferenceTarget",
    "ReferenceWindow",
    "check_stamp",
    "rpy_from_quat",
    "yaw_from_quat",
    "wrap_angle",
]


def rpy_from_quat(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw [rad] (ZYX Euler) of a (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def yaw_from_quat(q: np.ndarray) -> float:
    return float(rpy_from_quat(q)[2])


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Angle wrapped into [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class ReferenceTarget:
    """What the trackers consume at one tick.

    Attributes:
        root_pos_m: Reference root position in the world [m].
        root_quat: Reference root orientation (w, x, y, z).
        joint_pos: Reference joint angles, SDK order [rad].
        joint_vel: Finite-difference joint velocities [rad/s].
        root_lin_vel_w: Root linear velocity in the world frame [m/s].
        root_ang_vel_w: Root angular velocity in the world frame [rad/s].
        stamp_ns: Stamp of the newest reference in the window.
        seq: Its sequence number.
    """

    root_pos_m: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    root_lin_vel_w: np.ndarray
    root_ang_vel_w: np.ndarray
    stamp_ns: int = 0
    seq: int = 0

    def held(self) -> ReferenceTarget:
        """The same pose with all velocities zero (what HOLD tracks)."""
        z3 = np.zeros(3)
        return ReferenceTarget(
            self.root_pos_m,
            self.root_quat,
            self.joint_pos,
            np.zeros_like(self.joint_vel),
            z3,
            z3,
            self.stamp_ns,
            self.seq,
        )


@dataclass(frozen=True)
class ReferenceLimits:
    """Bounds of what the tracker receives, and of reference and robot-state stamps.

    Velocity bounds: the G1's top walking speed is 2 m/s (Unitree's figure) and a person
    turns on the spot at up to ~3 rad/s; a human joint rarely exceeds ~10 rad/s outside
    throwing. The finite differences are clipped to them (linear velocity and angular
    velocity by their norm, joints per joint).

    Attributes:
        max_root_speed_m_s: Largest root linear speed handed to the tracker [m/s].
        max_root_rate_rad_s: Largest root angular speed handed to the tracker [rad/s].
        max_joint_speed_rad_s: Largest joint speed handed to the tracker [rad/s].
        future_tolerance_s: A reference or robot state may be stamped this far ahead of
            the controller's clock [s]; later ones are rejected (FutureStampError).
        max_age_s: A reference or robot state stamped longer ago than this is rejected
            (StaleStampError) [s].
    """

    max_root_speed_m_s: NonNegative[float] = 2.0
    max_root_rate_rad_s: NonNegative[float] = 3.0
    max_joint_speed_rad_s: NonNegative[float] = 10.0
    future_tolerance_s: NonNegative[float] = 0.2
    max_age_s: NonNegative[float] = 1.0

    def __post_init__(self) -> None:
        check_bounds(self)


def check_stamp(msg: Message, now_ns: int, limits: ReferenceLimits) -> None:
    """Raise if ``msg`` (a reference or a robot state) is stamped beyond the limits around
    the receiver's clock ``now_ns`` [ns].

    Raises:
        FutureStampError: stamp − now > ``future_tolerance_s``.
        StaleStampError: now − stamp > ``max_age_s``.
    """
    what = "reference" if isinstance(msg, Reference) else "robot state"
    check_stamp_window(
        f"{what} seq {msg.seq}", msg.stamp_ns, now_ns, limits.future_tolerance_s, limits.max_age_s
    )


def _clip_norm(v: np.ndarray, bound: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (bound / n) if n > bound else v


class ReferenceWindow:
    """The last ``size`` distinct references, oldest first.

    Args:
        size: How many references to keep.
        span: Samples the backward differences span (1 = newest minus previous).
        max_dt_s: Differences over a longer gap than this are not trusted (velocity 0).
        limits: Bounds of the velocities :meth:`target` hands out.
    """

    def __init__(
        self,
        size: int = 8,
        span: int = 2,
        max_dt_s: float = 0.25,
        limits: ReferenceLimits = ReferenceLimits(),
    ):
        self._buf: deque[Reference] = deque(maxlen=max(size, span + 1))
        self.span = span
        self.max_dt_s = max_dt_s
        self.limits = limits
        self.clipped = 0  # targets whose velocities were clipped

    def __len__(self) -> int:
        return len(self._buf)

    def clear(self) -> None:
        self._buf.clear()

    @property
    def newest(self) -> Reference | None:
        return self._buf[-1] if self._buf else None

    def push(self, ref: Reference) -> bool:
        """Add a reference; False (and ignored) if it is not newer than the newest."""
        if self._buf and (ref.stamp_ns <= self._buf[-1].stamp_ns):
            return False
        self._buf.append(ref)
        return True

    def target(self) -> ReferenceTarget | None:
        if not self._buf:
            return None
        new = self._buf[-1]
        old = self._buf[max(0, len(self._buf) - 1 - self.span)]
        dt = (new.stamp_ns - old.stamp_ns) * 1e-9
        if old is new or not 0 < dt <= self.max_dt_s:
            lin = np.zeros(3)
            ang = np.zeros(3)
            jv = np.zeros_like(new.joint_pos)
        else:
            lin = (new.root_pos_m - old.root_pos_m) / dt
            jv = (new.joint_pos - old.joint_pos) / dt
            dq = quat_mul(new.root_quat, quat_conj(old.root_quat))  # world-frame rotation old → new
            if dq[0] < 0:
                dq = -dq
            s = np.linalg.norm(dq[1:])
            angle = 2 * np.arctan2(s, dq[0])
            ang = (dq[1:] / s * angle / dt) if s > 1e-12 else np.zeros(3)
            lim = self.limits
            raw = (lin, ang, jv)
            lin = _clip_norm(lin, lim.max_root_speed_m_s)
            ang = _clip_norm(ang, lim.max_root_rate_rad_s)
            jv = np.clip(jv, -lim.max_joint_speed_rad_s, lim.max_joint_speed_rad_s)
            self.clipped += not all(
                np.array_equal(a, b) for a, b in zip(raw, (lin, ang, jv), strict=True)
            )
        return ReferenceTarget(
            root_pos_m=np.array(new.root_pos_m),
            root_quat=np.array(new.root_quat),
            joint_pos=np.array(new.joint_pos),
            joint_vel=jv,
            root_lin_vel_w=lin,
            root_ang_vel_w=ang,
            stamp_ns=new.stamp_ns,
            seq=new.seq,
        )


def root_frame_velocity(target: ReferenceTarget) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity of the reference root in its own frame."""
    rt = mat_from_quat(target.root_quat).T
    return rt @ target.root_lin_vel_w, rt @ target.root_ang_vel_w


class StateGate:
    """The robot states a service trusts (the controller's loop, retarget's demonstration
    start): the bus subscriber's callback is :meth:`push`.

    A state is accepted when its ``source`` is the robot bridge's, its stamp lies within
    ``limits`` (``future_tolerance_s`` ahead, ``max_age_s`` behind) of this host's clock,
    and its ``seq`` is newer than the last accepted one; a restarted bridge's new sequence
    is taken once no state was accepted for ``seq_reset_s``. Anything else (a replayed
    recording's states, a second publisher) is counted by error class in ``rejected``
    (keys ``state_<ErrorClass>``) and never displaces the newest accepted state. Thread
    safe: :meth:`push` from Zenoh's thread, :meth:`latest` from the loop.

    Args:
        robot_source: The bridge's ``source`` (its service name).
        limits: Stamp bounds (shared with the references').
        seq_reset_s: Quiet time after which a lower ``seq`` starts a new sequence [s].
    """

    def __init__(self, robot_source: str, limits: ReferenceLimits, seq_reset_s: float = 0.5):
        self.robot_source = robot_source
        self.limits = limits
        self.seq_reset_s = seq_reset_s
        self.rejected: collections.Counter[str] = collections.Counter()
        self.last_rejection = ""
        self._lock = threading.Lock()
        self._state: RobotState | None = None
        self._received = 0.0  # monotonic [s]

    def push(self, state: RobotState) -> None:
        now = time.monotonic()
        try:
            if state.source != self.robot_source:
                raise ForeignSourceError(
                    f"robot state from {state.source!r}, not the robot bridge "
                    f"{self.robot_source!r}; rejected"
                )
            check_stamp(state, now_ns(), self.limits)
            with self._lock:
                last, fresh = self._state, now - self._received < self.seq_reset_s
                if last is not None and fresh and state.seq <= last.seq:
                    raise OutOfOrderError(
                        f"robot state seq {state.seq} is not newer than seq {last.seq}"
                    )
                self._state, self._received = state, now
        except BifrostError as err:
            with self._lock:
                self.rejected[f"state_{type(err).__name__}"] += 1
                self.last_rejection = f"{type(err).__name__}: {err}"

    def latest(self, max_age_s: float) -> RobotState | None:
        """The newest accepted state if it arrived less than ``max_age_s`` [s] ago, else None."""
        with self._lock:
            if self._state is None or time.monotonic() - self._received > max_age_s:
                return None
            return self._state

    def age_s(self) -> float:
        """Seconds since the newest accepted state arrived (inf if none)."""
        with self._lock:
            return float("inf") if self._state is None else time.monotonic() - self._received
