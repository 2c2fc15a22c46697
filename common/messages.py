"""Typed bus messages, their msgpack wire format and their validation.

Wire format: a msgpack map ``{"schema": name, "v": version, "stamp_ns", "seq", "source",
<fields>}``; numpy arrays travel as ``{"dtype": "<f8", "shape": [..], "data": raw bytes}``.
No pickle, ever. :func:`decode` rejects unknown schemas, wrong shapes or dtypes, NaN/inf
and non-unit quaternions with a typed :class:`~common.errors.MessageError`; callers count
those by class name and drop the message.

Every message carries ``stamp_ns`` (when the thing happened, after latency correction,
on the wall clock ``time.time_ns()``), ``seq`` (per-publisher counter) and ``source``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from common.errors import (
    DecodeError,
    FutureStampError,
    NonFiniteError,
    QuaternionError,
    SchemaError,
    ShapeError,
    StaleStampError,
)
from common.g1 import NUM_JOINTS

__all__ = [
    "ActionChunk",
    "ArraySpec",
    "CameraFrame",
    "GripperCommand",
    "GripperState",
    "Heartbeat",
    "JointCommand",
    "KeypointFrame",
    "LowerBody",
    "Message",
    "Reference",
    "RobotState",
    "SCHEMAS",
    "SafetyCommand",
    "check_stamp_window",
    "decode",
    "encode",
    "now_ns",
]

M = TypeVar("M", bound="Message")
QUAT_TOL = 1e-3  # |‖q‖ − 1| accepted on the wire


def now_ns() -> int:
    """Wall-clock time [ns], the clock every ``stamp_ns`` uses."""
    return time.time_ns()


def check_stamp_window(
    what: str, stamp_ns: int, now_ns: int, future_tolerance_s: float, max_age_s: float
) -> None:
    """Raise unless ``now_ns − max_age_s ≤ stamp_ns ≤ now_ns + future_tolerance_s``: a message's
    stamp against the receiver's clock ``now_ns`` [ns; the bounds in s].

    Raises:
        FutureStampError: stamp − now > ``future_tolerance_s`` (the sender's clock runs ahead).
        StaleStampError: now − stamp > ``max_age_s`` (a replay, or the sender's clock behind).
    """
    lead_s = (stamp_ns - now_ns) * 1e-9
    if lead_s > future_tolerance_s:
        raise FutureStampError(
            f"{what} stamped {lead_s:.3f} s ahead of the receiver's clock "
            f"(tolerance {future_tolerance_s} s); is the sender's clock synchronised?"
        )
    if -lead_s > max_age_s:
        raise StaleStampError(f"{what} (by its stamp)", -lead_s, max_age_s)


@dataclass(frozen=True)
class ArraySpec:
    """Shape and dtype of one array field.

    Attributes:
        dtype: numpy dtype the field is stored and sent as.
        shape: Ints are fixed; strings name a dimension bound by its first use, so all
            fields of one message agree (e.g. ``("K", 3)`` and ``("K", 4)``).
        quat: The last axis holds (w, x, y, z) quaternions that must be of unit norm.
        finite: NaN and inf are rejected.
        optional: The field may be None (e.g. sim-only ground truth).
    """

    dtype: str
    shape: tuple[int | str, ...]
    quat: bool = False
    finite: bool = True
    optional: bool = False


SCHEMAS: dict[str, type[Message]] = {}


@dataclass(frozen=True, kw_only=True)
class Message:
    """Base of all bus messages. Subclasses declare ``SCHEMA``, ``VERSION`` and ``ARRAYS``."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {}

    stamp_ns: int
    seq: int = 0
    source: str = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.SCHEMA:
            SCHEMAS[cls.SCHEMA] = cls

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        for name, spec in self.ARRAYS.items():
            value = getattr(self, name)
            if value is None:
                if not spec.optional:
                    raise ShapeError(f"{self.SCHEMA}.{name} is required")
                continue
            arr = _as_array(self.SCHEMA, name, value, spec)
            _check_shape(self.SCHEMA, name, arr, spec, dims)
            if spec.finite and not np.isfinite(arr).all():
                raise NonFiniteError(f"{self.SCHEMA}.{name} holds NaN or inf")
            if spec.quat:
                self._check_quat(name, arr)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not isinstance(self.stamp_ns, int) or self.stamp_ns < 0:
            raise ShapeError(
                f"{self.SCHEMA}.stamp_ns must be a non-negative int, got {self.stamp_ns!r}"
            )
        if not isinstance(self.seq, int) or not isinstance(self.source, str):
            raise ShapeError(f"{self.SCHEMA}: seq must be an int and source a str")
        self.validate()

    def _check_quat(self, name: str, arr: np.ndarray) -> None:
        norms = np.linalg.norm(arr, axis=-1)
        bad = np.abs(norms - 1.0) > QUAT_TOL
        mask = self.quat_mask(name)
        if mask is not None:
            bad &= mask
        if np.any(bad):
            raise QuaternionError(
                f"{self.SCHEMA}.{name} has non-unit quaternions (norms"
                f" {np.round(norms[bad], 4).tolist()})"
            )

    def quat_mask(self, name: str) -> np.ndarray | None:
        """Entries whose quaternions must be unit; None means all. Overridden for masks."""
        return None

    def validate(self) -> None:
        """Cross-field checks of a subclass; raise a MessageError."""

    def age_s(self, now: int | None = None) -> float:
        """How old this message is [s] against the wall clock."""
        return ((now_ns() if now is None else now) - self.stamp_ns) * 1e-9


#: The dtype kinds an array field of each kind accepts: widening is fine (int -> float),
#: narrowing a float to an int or bool is not.
_WIDENS_FROM = {"f": "biuf", "i": "biu", "u": "bu", "b": "b"}


def _as_array(schema: str, name: str, value: Any, spec: ArraySpec) -> np.ndarray:
    arr = np.asarray(value)
    target = np.dtype(spec.dtype)
    if arr.dtype.kind not in _WIDENS_FROM[target.kind]:
        raise ShapeError(f"{schema}.{name} has dtype {arr.dtype}, expected {target}")
    return np.array(arr, dtype=target)  # an owned copy, frozen by the caller


def _check_shape(
    schema: str, name: str, arr: np.ndarray, spec: ArraySpec, dims: dict[str, int]
) -> None:
    expected = tuple(dims.get(d, -1) if isinstance(d, str) else d for d in spec.shape)
    ok = arr.ndim == len(spec.shape)
    if ok:
        for d, want, got in zip(spec.shape, expected, arr.shape, strict=True):
            if isinstance(d, str) and want == -1:
                dims[d] = got  # first use binds a named dimension
            elif want != got:
                ok = False
    if not ok:
        pretty = tuple(dims.get(d, d) if isinstance(d, str) else d for d in spec.shape)
        raise ShapeError(f"{schema}.{name} has shape {arr.shape}, expected {pretty}")


# ---------------------------------------------------------------------------- messages


@dataclass(frozen=True, kw_only=True)
class KeypointFrame(Message):
    """One frame of K keypoint poses in the world frame (z up, x forward) [m].

    ``valid[i]`` is False for a keypoint the tracker lost; its pose is then meaningless
    and SKR refuses the frame.
    """

    SCHEMA: ClassVar[str] = "bifrost.KeypointFrame"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "pos_m": ArraySpec("<f8", ("K", 3)),
        "quat": ArraySpec("<f8", ("K", 4), quat=True),
        "valid": ArraySpec("|b1", ("K",)),
    }
    pos_m: np.ndarray
    quat: np.ndarray
    valid: np.ndarray

    @classmethod
    def from_poses(cls, poses: np.ndarray, stamp_ns: int = 0) -> KeypointFrame:
        """A frame of valid keypoints from (K, 4, 4) homogeneous poses [m]."""
        from common.geometry import quat_from_mat

        poses = np.asarray(poses, dtype=float)
        return cls(
            stamp_ns=stamp_ns,
            pos_m=poses[:, :3, 3],
            quat=quat_from_mat(poses[:, :3, :3]),
            valid=np.ones(len(poses), bool),
        )

    def quat_mask(self, name: str) -> np.ndarray | None:
        return np.asarray(self.valid, dtype=bool)

    def validate(self) -> None:
        if len(self.pos_m) not in (5, 7):
            raise ShapeError(
                f"{self.SCHEMA} carries {len(self.pos_m)} keypoints; valid layouts: 5 (K5), 7 (K7)"
            )


@dataclass(frozen=True, kw_only=True)
class GripperState(Message):
    """Widths of the left and right gripper [m]; ``valid`` False where a driver is silent."""

    SCHEMA: ClassVar[str] = "bifrost.GripperState"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "width_m": ArraySpec("<f8", (2,)),
        "valid": ArraySpec("|b1", (2,)),
    }
    width_m: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True, kw_only=True)
class GripperCommand(Message):
    """Target jaw openings of the robot's left and right gripper [m], due at ``stamp_ns``.

    Like a :class:`Reference`, ``stamp_ns`` is when the widths are due (a policy chunk
    step's time, or the capture time of the recorded widths); the robot bridge refuses a
    command stamped too far from its clock and clamps the widths to the stroke.
    """

    SCHEMA: ClassVar[str] = "bifrost.GripperCommand"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {"width_m": ArraySpec("<f8", (2,))}
    width_m: np.ndarray


@dataclass(frozen=True, kw_only=True)
class CameraFrame(Message):
    """One wrist-camera image; ``stamp_ns`` is capture time minus calibrated latency."""

    SCHEMA: ClassVar[str] = "bifrost.CameraFrame"
    side: str
    encoding: str = "jpeg"
    width: int = 224
    height: int = 224
    data: bytes = b""

    def validate(self) -> None:
        if self.side not in ("left", "right"):
            raise ShapeError(f"{self.SCHEMA}.side is {self.side!r}; valid sides: left, right")
        if self.encoding not in ("jpeg", "png"):
            raise ShapeError(
                f"{self.SCHEMA}.encoding is {self.encoding!r}; valid encodings: jpeg, png"
            )
        if not isinstance(self.data, bytes) or not self.data:
            raise ShapeError(f"{self.SCHEMA}.data must be non-empty bytes")


@dataclass(frozen=True, kw_only=True)
class Reference(Message):
    """The 36-D whole-body reference of SKR: root pose in the world frame and 29 joints.

    Attributes:
        residual_m: Per-keypoint position residual of the IK solve [m] (diagnostic).
        converged: Whether the IK met its tolerance within its iteration budget.
        ok: The residuals are within the retargeter's acceptance bounds. A flagged
            reference (False) is still a feasible configuration inside the joint limits,
            but it does not reach every keypoint target (e.g. a reach beyond the G1's arm).
    """

    SCHEMA: ClassVar[str] = "bifrost.Reference"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "root_pos_m": ArraySpec("<f8", (3,)),
        "root_quat": ArraySpec("<f8", (4,), quat=True),
        "joint_pos": ArraySpec("<f8", (NUM_JOINTS,)),
        "residual_m": ArraySpec("<f8", ("K",)),
    }
    root_pos_m: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    residual_m: np.ndarray = field(default_factory=lambda: np.zeros(5))
    converged: bool = True
    ok: bool = True

    def as_vector(self) -> np.ndarray:
        """The 36-D vector [root pos (3), root quat wxyz (4), joints (29)]."""
        return np.concatenate([self.root_pos_m, self.root_quat, self.joint_pos])


@dataclass(frozen=True, kw_only=True)
class LowerBody(Message):
    """q_low of the paper: 12 leg and 3 waist joint angles [rad], SDK order."""

    SCHEMA: ClassVar[str] = "bifrost.LowerBody"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {"joint_pos": ArraySpec("<f8", (15,))}
    joint_pos: np.ndarray


@dataclass(frozen=True, kw_only=True)
class RobotState(Message):
    """Proprioception of the G1 (29 joints, SDK order) and its pelvis IMU.

    The ``base_*`` fields are the true base pose and velocity; only a simulator has them.
    ``gripper_width_m`` holds the measured jaw openings (left, right) [m] of a robot with
    grippers, None without. ``sim_qpos`` is a simulator's whole MuJoCo ``qpos`` (robot,
    fingers and free objects), what its simulated wrist cameras render; None elsewhere.
    """

    SCHEMA: ClassVar[str] = "bifrost.RobotState"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "q": ArraySpec("<f8", (NUM_JOINTS,)),
        "dq": ArraySpec("<f8", (NUM_JOINTS,)),
        "tau": ArraySpec("<f8", (NUM_JOINTS,)),
        "imu_quat": ArraySpec("<f8", (4,), quat=True),
        "imu_gyro": ArraySpec("<f8", (3,)),
        "imu_acc": ArraySpec("<f8", (3,)),
        "base_pos_m": ArraySpec("<f8", (3,), optional=True),
        "base_quat": ArraySpec("<f8", (4,), quat=True, optional=True),
        "base_lin_vel": ArraySpec("<f8", (3,), optional=True),
        "gripper_width_m": ArraySpec("<f8", (2,), optional=True),
        "sim_qpos": ArraySpec("<f8", ("N",), optional=True),
    }
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    imu_quat: np.ndarray
    imu_gyro: np.ndarray
    imu_acc: np.ndarray
    base_pos_m: np.ndarray | None = None
    base_quat: np.ndarray | None = None
    base_lin_vel: np.ndarray | None = None
    gripper_width_m: np.ndarray | None = None
    sim_qpos: np.ndarray | None = None


@dataclass(frozen=True, kw_only=True)
class JointCommand(Message):
    """PD targets for the 29 joints: τ = kp (q_des − q) − kd q̇. ``mode`` is the safety state."""

    SCHEMA: ClassVar[str] = "bifrost.JointCommand"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "q_des": ArraySpec("<f8", (NUM_JOINTS,)),
        "kp": ArraySpec("<f8", (NUM_JOINTS,)),
        "kd": ArraySpec("<f8", (NUM_JOINTS,)),
    }
    q_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    mode: str = "active"

    def validate(self) -> None:
        if np.any(self.kp < 0) or np.any(self.kd < 0):
            raise ShapeError(f"{self.SCHEMA} gains must be non-negative")


@dataclass(frozen=True, kw_only=True)
class SafetyCommand(Message):
    """An operator's e-stop or re-arm, for every robot-side service of one robot id.

    ``estop`` latches damping in the robot bridge (and the controller) until a
    ``rearm``; the bridge acts on it whatever the controller does. ``source`` names the
    sender (who may send it is the secured profile's ACL).

    Attributes:
        action: ``estop`` or ``rearm``.
        reason: Free text for the logs and the status ("operator", "test", ...).
    """

    SCHEMA: ClassVar[str] = "bifrost.SafetyCommand"
    ACTIONS: ClassVar[tuple[str, ...]] = ("estop", "rearm")
    action: str
    reason: str = ""

    def validate(self) -> None:
        if self.action not in self.ACTIONS:
            raise ShapeError(
                f"{self.SCHEMA}.action is {self.action!r}; valid actions: {', '.join(self.ACTIONS)}"
            )
        if not isinstance(self.reason, str):
            raise ShapeError(f"{self.SCHEMA}.reason must be a str")


@dataclass(frozen=True, kw_only=True)
class ActionChunk(Message):
    """A decoded policy chunk: H future keypoint targets (eq. rel_decode) and gripper widths.

    Targets are in the pelvis frame at query time; ``pelvis_pos_m``/``pelvis_quat`` give
    that frame in the world so SKR can place them. ``step_stamps_ns[h]`` is when step h is
    due. ``stamp_ns`` is the observation (query) time.
    """

    SCHEMA: ClassVar[str] = "bifrost.ActionChunk"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "pos_m": ArraySpec("<f8", ("H", "K", 3)),
        "quat": ArraySpec("<f8", ("H", "K", 4), quat=True),
        "gripper_width_m": ArraySpec("<f8", ("H", 2)),
        "step_stamps_ns": ArraySpec("<i8", ("H",)),
        "pelvis_pos_m": ArraySpec("<f8", (3,)),
        "pelvis_quat": ArraySpec("<f8", (4,), quat=True),
    }
    pos_m: np.ndarray
    quat: np.ndarray
    gripper_width_m: np.ndarray
    step_stamps_ns: np.ndarray
    pelvis_pos_m: np.ndarray
    pelvis_quat: np.ndarray

    def validate(self) -> None:
        if self.pos_m.shape[1] not in (5, 7):
            raise ShapeError(
                f"{self.SCHEMA} carries {self.pos_m.shape[1]} keypoints; valid layouts: 5, 7"
            )
        if np.any(np.diff(self.step_stamps_ns) <= 0):
            raise ShapeError(f"{self.SCHEMA}.step_stamps_ns must increase strictly")


@dataclass(frozen=True, kw_only=True)
class Heartbeat(Message):
    """A service's health, published from its own main loop (a hung loop stops it).

    Attributes:
        state: Service-defined state ("running", "hold", "no device", ...).
        rates_hz: Observed input/output rates by stream name.
        latencies_ms: Named latencies (e.g. "solve_p99").
        errors: Error counters by error class name.
        last_error: Text of the most recent error ("" when none).
        info: Further scalar figures (residuals, iterations, ...).
    """

    SCHEMA: ClassVar[str] = "bifrost.Heartbeat"
    service: str
    state: str = "running"
    pid: int = 0
    uptime_s: float = 0.0
    rates_hz: dict[str, float] = field(default_factory=dict)
    latencies_ms: dict[str, float] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    last_error: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        for name in ("rates_hz", "latencies_ms", "errors", "info"):
            table = getattr(self, name)
            if not isinstance(table, dict) or not all(isinstance(k, str) for k in table):
                raise ShapeError(f"{self.SCHEMA}.{name} must be a map with string keys")


# ---------------------------------------------------------------------------- wire format


def _pack_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"dtype": value.dtype.str, "shape": list(value.shape), "data": value.tobytes()}
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return value


def encode(msg: Message, *, seq: int | None = None, source: str | None = None) -> bytes:
    """msgpack bytes of a message (schema name and version included).

    ``seq`` and ``source`` override the message's own on the wire (publishers stamp them).
    """
    body: dict[str, Any] = {"schema": msg.SCHEMA, "v": msg.VERSION}
    for f in dataclasses.fields(msg):
        body[f.name] = _pack_value(getattr(msg, f.name))
    if seq is not None:
        body["seq"] = seq
    if source is not None:
        body["source"] = source
    payload = msgpack.packb(body, use_bin_type=True)
    assert payload is not None  # packb resets its packer after each object: always bytes
    return payload


def _unpack_array(schema: str, name: str, raw: Any, spec: ArraySpec) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
        raise DecodeError(f"{schema}.{name} is not an encoded array")
    try:
        dtype = np.dtype(raw["dtype"])
    except TypeError:
        raise ShapeError(f"{schema}.{name} has unknown dtype {raw['dtype']!r}") from None
    if dtype != np.dtype(spec.dtype):
        raise ShapeError(f"{schema}.{name} has dtype {dtype}, expected {np.dtype(spec.dtype)}")
    shape = raw["shape"]
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ShapeError(f"{schema}.{name} has invalid shape {shape!r}")
    data = raw["data"]
    if not isinstance(data, bytes) or len(data) != dtype.itemsize * math.prod(shape):
        raise ShapeError(
            f"{schema}.{name}: {len(data) if isinstance(data, bytes) else '?'} bytes "
            f"do not fill shape {shape} of {dtype}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


@functools.cache
def _field_names(cls: type[Message]) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls))


def decode(data: bytes, expected: type[M] | None = None) -> M:
    """Decode and validate a message.

    Args:
        data: The payload bytes.
        expected: The message type the caller subscribed to; another schema is rejected.

    Raises:
        DecodeError: not msgpack or not the message layout.
        SchemaError: unknown schema, unsupported version, or not ``expected``.
        ShapeError, NonFiniteError, QuaternionError: a field fails validation.
    """
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"payload is not msgpack: {type(err).__name__}: {err}") from None
    if not isinstance(body, dict):
        raise DecodeError(f"payload is a msgpack {type(body).__name__}, not a map")
    name, version = body.pop("schema", None), body.pop("v", None)
    cls = SCHEMAS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise SchemaError(f"unknown schema {name!r}; known schemas: {', '.join(sorted(SCHEMAS))}")
    if version != cls.VERSION:
        raise SchemaError(
            f"{name} version {version!r} is not supported; this build speaks version {cls.VERSION}"
        )
    if expected is not None and cls is not expected:
        raise SchemaError(f"expected {expected.SCHEMA}, got {name}")
    names = _field_names(cls)
    if not set(body) <= names:
        raise DecodeError(f"{name} has unknown fields {sorted(set(body) - names)}")
    for key, spec in cls.ARRAYS.items():
        if body.get(key) is not None:
            body[key] = _unpack_array(name, key, body[key], spec)
    try:
        return cls(**body)  # type: ignore[return-value]
    except TypeError as err:
        raise DecodeError(f"{name}: {err}") from None
