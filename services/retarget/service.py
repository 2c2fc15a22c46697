"""The retarget service: keypoints (or policy chunks) in, G1 references out, on the bus.

Collection mode: every :class:`~common.messages.KeypointFrame` on ``capture/keypoints``
is retargeted (SKR by default) and published as a :class:`~common.messages.Reference`
plus the lower-body joints :class:`~common.messages.LowerBody` (q_low), both stamped with
the keypoint frame's stamp. The first frame, and the first after a gap longer than
``reset_after_gap_s``, starts a new demonstration: the retargeter is reset to its nominal
standing pose placed at the robot's measured pelvis x, y and heading (the base pose of the
newest :class:`~common.messages.RobotState`), so that SKR aligns the demonstration's first
pelvis position and heading on where the robot stands, and the references and q_low
start there. The warm start keeps the nominal joints: the IK's null space (K5 leaves the
knees free) then does not depend on the robot's posture.

Gripper widths travel beside the keypoints as :class:`~common.messages.GripperCommand`
on ``retarget/gripper``, due at the keypoints' times: in collection mode each
:class:`~common.messages.GripperState` on ``capture/gripper`` (live or replayed) becomes
one with its own stamp (held jaws optionally squeezed: :func:`squeezed_widths`); in
deployment mode each chunk step that falls due publishes its
``gripper_width_m`` (squeezed alike: the policy predicts the measured widths it learned
from) with the step's stamp, the same moment and stamp as its reference
(and also when the step's solve is flagged or fails: the fingers need no IK). This
service is where chunk steps become due, so the widths share that schedule, its dropped
past steps and its newer-chunk-replaces rule, with no second scheduler.

Deployment mode: each :class:`~common.messages.ActionChunk` from the policy holds targets
in its query-time pelvis frame (eq. rel_decode, decoded by the policy service against the
keypoints of the reference the controller tracked at the observation time, the frame the
training data encodes its actions in); its steps are solved and published when they fall
due, steps already in the past are dropped, and a newer chunk replaces the rest of the
old one. The chunk's targets are placed in the world by the chunk's own
``pelvis_pos_m``/``pelvis_quat`` (that reference's root), so a chunk that asks to stand
still continues the tracked reference exactly, and one observed while the reference
moved continues it where it was at the observation time. SKR runs with
``deployment_reg_weight`` as λ_q: the policy's targets sit within millimetres of the
robot's own keypoints, and with the collection-mode λ_q (1e-4 against foot weights of
100) millimetre jitter of the pelvis–foot distance near a stretched knee (1–6 cm/rad)
swings the knee by tenths of a radian per step and traps it at its lower limit, past
straight, where the IK cannot reach a shorter leg (flagged solves).

Collection mode gates every frame before SKR (:mod:`services.retarget.gate`): a frame
stamped ahead of this host's clock, too old, out of order, or whose keypoints moved
faster than a human can since the last accepted frame is dropped and counted under its
own error class; a jump that persists for the gate's confirmation is a new demonstration
segment (SKR re-aligns).

Deployment mode bounds each step's targets before the solve, with the same per-keypoint
speeds: the whole body moves the fraction α = min(1, min_k b_k / ‖p_k − p_prev,k‖, min_k
(ω_k Δt + slack) / θ_k) of the way from the previous targets, with b_k = min(v_k Δt + slack,
``max_step_lead_m``) and θ_k the keypoint's turn (each limited step counted as
``limited``). p_prev is the last published (accepted) solve's targets: an accepted solve
meets its residual bounds, so these are the robot keypoints of the reference the
controller tracks (its current pose), without a subscription to the robot state. A solve
that is still flagged is not executed: the last accepted reference is re-published with
the step's stamp (counted as ``held``), and the next solve warm-starts from it.

Bad input (NaN, zero quaternion, a missing keypoint, a target metres away) never produces
a reference: the frame is dropped, counted by error class and named in the heartbeat's
``last_error``. In collection mode a solve whose residuals exceed the acceptance bounds
(a target beyond the G1's reach) is still a feasible configuration inside the joint
limits: it is published flagged (``Reference.ok`` False) and counted as a
:class:`ResidualError`. Nothing ends the loop but a stop request.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro

from common.bounds import NonNegative, Positive, check_bounds
from common.bus import Bus, BusConfig
from common.errors import BifrostError, ConfigError
from common.g1 import Keypoint
from common.geometry import (
    interp_linear,
    interp_quat,
    mat_from_quat,
    quat_conj,
    quat_from_mat,
    quat_mul,
    slerp,
    transform,
)
from common.lifecycle import stop_on_signals
from common.messages import (
    ActionChunk,
    GripperCommand,
    GripperState,
    KeypointFrame,
    LowerBody,
    Reference,
    now_ns,
)
from common.realtime import set_rt_priority
from common.topics import (
    ACTION_CHUNK,
    GRIPPER,
    GRIPPER_COMMAND,
    KEYPOINTS,
    LOWER_BODY,
    REFERENCE,
    ROBOT_STATE,
)
from services.retarget.base import (
    RetargetResult,
    make_retargeter,
    validate_keypoints,
)
from services.retarget.gate import GateConfig, KeypointGate
from services.retarget.gmr import GmrConfig
from services.retarget.skr import SkrConfig
from tracking.reference import ReferenceLimits, StateGate

__all__ = [
    "ChunkExecutor",
    "DueStep",
    "ResidualError",
    "RetargetConfig",
    "RetargetService",
    "RetargeterConfig",
    "reference_of",
    "run",
    "squeezed_widths",
]

log = logging.getLogger("bifrost.retarget")
_MODES = ("collection", "deployment")


class ResidualError(BifrostError):
    """The IK finished but its residuals exceed the acceptance bounds; the reference is flagged."""


def squeezed_widths(width_m: np.ndarray, held_below_m: float, squeeze_m: float) -> np.ndarray:
    """The gripper command of measured jaw widths [m]: a jaw narrower than ``held_below_m``
    (held short of open: on an object) is commanded ``squeeze_m`` narrower, at least 0,

        w_cmd = max(w − squeeze_m, 0)  if w < held_below_m,  else w,

    so that the robot's force-limited position servo squeezes what the operator's gripper
    holds instead of only touching it (commanded to the object's width, the fingers stop at
    its faces with no grip force)."""
    w = np.asarray(width_m, dtype=float)
    return np.where(w < held_below_m, np.maximum(w - squeeze_m, 0.0), w)


def _residual_error(result: RetargetResult, consequence: str) -> ResidualError:
    """The ResidualError of a solve beyond the acceptance bounds, naming its worst keypoint."""
    worst = int(np.argmax(result.pos_residual_m))
    return ResidualError(
        f"IK residuals beyond the acceptance bounds (max {1e3 * result.pos_residual_m[worst]:.1f}"
        f" mm at {result.keypoints[worst].value},"
        f" {np.degrees(float(np.max(result.rot_residual_rad))):.1f} deg); {consequence}"
    )


#: The retargeter: a subcommand per backend (``retargeter:skr``, the paper's, or
#: ``retargeter:gmr``, the ablation baseline), each with its own settings.
RetargeterConfig = (
    Annotated[SkrConfig, tyro.conf.subcommand("skr")]
    | Annotated[GmrConfig, tyro.conf.subcommand("gmr")]
)


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class RetargetConfig:
    """Settings of the retarget service.

    Attributes:
        bus: How to reach the bus.
        mode: "collection" (human keypoints in) or "deployment" (policy chunks in).
        retargeter: The backend and its settings: SKR (``retargeter:skr``: layout, λ_leg,
            weights, calibration, iteration caps) or the GMR-style baseline
            (``retargeter:gmr``).
        gate: Stamp and speed bounds of keypoint frames (collection) and chunk steps (deployment).
        max_step_lead_m: Deployment: a step's keypoint target moves at most this far from
            the last accepted solve's [m].
        chunk_blend_steps: Deployment: a new chunk's first n executed steps are blended
            with the chunk it replaces (:meth:`ChunkExecutor.new_chunk`); 0 switches at
            once.
        max_turn_rad_s: Deployment: orientation speed bounds of the keypoint targets
            (pelvis, feet and knees, TCPs) [rad/s]: a person turns on the spot at up to
            ~3 rad/s, a foot rolls through a step at ~6, a wrist turns at up to ~10.
        turn_slack_rad: Added to every orientation bound: tracking and IK noise [rad].
        deployment_reg_weight: Deployment: SKR's λ_q (pull towards the previous solution)
            [1/rad²]; replaces ``retargeter.reg_weight`` of SKR in deployment mode.
        grip_squeeze_m: A measured width (collection) or a chunk step's width (deployment:
            the measured widths the policy learned) below ``grip_held_below_m`` is
            commanded this much narrower (:func:`squeezed_widths`) [m]; 0 commands the
            widths as they are.
        grip_held_below_m: A width below this is a jaw held on an object [m] (the
            operator's gripper opens to more).
        reset_after_gap_s: A keypoint gap longer than this starts a new demonstration [s].
        robot_state_max_age_s: Collection: a new demonstration starts at the pelvis x, y
            and heading of the newest robot state if it arrived less than this ago [s];
            otherwise at the retargeter's nominal pose (the origin, heading 0).
        robot_source: The robot bridge's service name: only its states, fresh and in
            sequence (:class:`~tracking.reference.StateGate`), place a demonstration; a
            replayed or foreign state is counted (``state_<ErrorClass>``) and ignored.
        idle_after_s: No input for this long reports the state "idle" [s].
        heartbeat_period_s: Heartbeat period [s].
        service_name: Name on the bus (liveliness, heartbeat).
        rt_priority: SCHED_FIFO priority (1-99) of the process; 0 keeps normal scheduling.
    """

    bus: BusConfig = field(default_factory=BusConfig)
    mode: str = "collection"
    retargeter: RetargeterConfig = field(default_factory=SkrConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    max_step_lead_m: float = 0.3
    chunk_blend_steps: NonNegative[int] = 8
    max_turn_rad_s: tuple[float, float, float] = (3.0, 6.0, 10.0)
    turn_slack_rad: float = 0.05
    deployment_reg_weight: float = 0.1
    grip_squeeze_m: NonNegative[float] = 0.0
    grip_held_below_m: Positive[float] = 0.075
    reset_after_gap_s: float = 2.0
    robot_state_max_age_s: float = 0.5
    robot_source: str = "robot"
    idle_after_s: float = 1.0
    heartbeat_period_s: float = 0.5
    service_name: str = "retarget"
    rt_priority: int = 0

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(
                f"retarget mode {self.mode!r} is not valid; valid modes: {', '.join(_MODES)}"
            )
        check_bounds(self)

    @property
    def num_keypoints(self) -> int:
        return self.retargeter.num_keypoints


def reference_of(stamp_ns: int, result: RetargetResult) -> Reference:
    """The :class:`~common.messages.Reference` the service publishes for a solve."""
    return Reference(
        stamp_ns=stamp_ns,
        root_pos_m=result.root_pos_m,
        root_quat=result.root_quat_wxyz,
        joint_pos=result.joints_rad,
        residual_m=result.pos_residual_m,
        converged=result.converged,
        ok=result.ok,
    )


@dataclass(frozen=True)
class DueStep:
    """One chunk step that fell due (deployment mode).

    Attributes:
        stamp_ns: The step's stamp (its send time) [ns].
        width_m: The gripper command (left, right) [m]: the step's widths, squeezed as
            :func:`squeezed_widths` with the config's ``grip_squeeze_m``.
        result: The reference to publish: the step's accepted solve, or (``held``) the last
            accepted one; None: nothing to publish.
        error: Why the step's own solve is not executed (bad targets, or residuals beyond
            the bounds); None when it is.
        held: The solve was flagged and the last accepted reference is re-published.
        what: The step's name for error reports.
    """

    stamp_ns: int
    width_m: np.ndarray
    result: RetargetResult | None
    error: BifrostError | None
    held: bool
    what: str


class ChunkExecutor:
    """Deployment mode without the bus: chunk steps, as they fall due on the caller's clock,
    solved into references (the module docstring's anchor, bounds, hold and drop rules).

    The retarget service drives it with the wall clock; a lockstep evaluation with the
    simulator's.

    Args:
        cfg: The service's settings (retargeter with ``deployment_reg_weight`` as SKR's
            λ_q, gate speeds, turn bounds, gripper squeeze).

    Attributes:
        limited: Steps whose targets were moved onto the bounds.
        held: Flagged solves replaced by the last accepted reference.
        dropped: Steps not executed because a later one was already due.
    """

    def __init__(self, cfg: RetargetConfig):
        self.cfg = cfg
        backend = cfg.retargeter
        if isinstance(backend, SkrConfig):
            backend = dataclasses.replace(backend, reg_weight=cfg.deployment_reg_weight)
        self.retargeter = make_retargeter(backend)
        self.gate = KeypointGate(cfg.gate, cfg.num_keypoints)
        pelvis, legs, hands = cfg.max_turn_rad_s
        self._turn_rad_s = np.array(
            [
                pelvis if kp is Keypoint.PELVIS else hands if kp.value.endswith("_tcp") else legs
                for kp in self.gate.keypoints
            ]
        )
        self.limited = 0
        self.held = 0
        self.dropped = 0
        self._good: tuple[np.ndarray, RetargetResult] | None = None  # targets, result accepted last
        self._good_stamp_ns = 0
        self._step_stamp_ns = 0  # stamp of the last step handled [ns]
        self.chunk: ActionChunk | None = None
        self._anchor = np.eye(4)  # world pose of the current chunk's pelvis frame
        self._next_step = 0
        self._outgoing: tuple[ActionChunk, np.ndarray] | None = None  # replaced chunk, anchor
        self._blended = 0  # steps of the current chunk executed while blending

    def new_chunk(self, chunk: ActionChunk) -> None:
        """Execute ``chunk`` from now on, its pelvis frame at the chunk's
        ``pelvis_pos_m``/``pelvis_quat``.

        Its first n = ``chunk_blend_steps`` executed steps are blended with the replaced
        chunk's targets at the same stamp (interpolated between its steps): the j-th
        (j = 1 … n) takes positions (1 − w) p_old + w p_new and orientations slerp(R_old,
        R_new, w), w = j / (n + 1); a stamp past the replaced chunk's last step takes the
        new targets. Two chunks predicted half a second apart disagree by centimetres (a
        learned policy's by up to 10 cm at the hands), and a switch at once hands the IK
        that jump in one step: the arms' and waist's solves then move tenths of a radian
        in 20 ms, which TWIST2 does not track standing.
        """
        if self.chunk is not None:
            self._outgoing = (self.chunk, self._anchor)
        self.chunk, self._next_step, self._blended = chunk, 0, 0
        self._anchor = transform(chunk.pelvis_pos_m, mat_from_quat(chunk.pelvis_quat))

    def _step_targets(self, chunk: ActionChunk, h: int) -> np.ndarray:
        """Step ``h``'s world targets (K, 4, 4), blended with the replaced chunk's
        (:meth:`new_chunk`)."""
        new = self._anchor @ transform(chunk.pos_m[h], mat_from_quat(chunk.quat[h]))
        stamp, n = chunk.step_stamps_ns[h], self.cfg.chunk_blend_steps
        if self._outgoing is None or self._blended >= n:
            return new
        old_chunk, old_anchor = self._outgoing
        stamps = old_chunk.step_stamps_ns
        if stamp > stamps[-1]:
            return new
        self._blended += 1
        w = self._blended / (n + 1)
        at = np.array([stamp])
        old_pos = interp_linear(stamps, old_chunk.pos_m, at)[0]
        old_quat = interp_quat(stamps, old_chunk.quat, at)[0]
        old = old_anchor @ transform(old_pos, mat_from_quat(old_quat))
        out = new.copy()
        out[:, :3, 3] = (1 - w) * old[:, :3, 3] + w * new[:, :3, 3]
        turn = slerp(quat_from_mat(old[:, :3, :3]), quat_from_mat(new[:, :3, :3]), w)
        out[:, :3, :3] = mat_from_quat(turn)
        return out

    def due_step(self, now_ns: int) -> DueStep | None:
        """The newest step of the current chunk due by ``now_ns`` [ns] and not yet handled,
        solved (older due ones are dropped); None when no step fell due."""
        chunk = self.chunk
        if chunk is None:
            return None
        stamps = chunk.step_stamps_ns
        due = int(np.searchsorted(stamps, now_ns, side="right"))
        if due <= self._next_step:
            return None
        self.dropped += due - self._next_step - 1  # more than one fell due: the newest matters
        h = due - 1
        self._next_step = due
        what = f"chunk seq {chunk.seq} step {h}"
        stamp = int(stamps[h])
        if stamp <= self._step_stamp_ns:  # a newer chunk's step due before the last one handled
            self.dropped += 1
            return None
        self._step_stamp_ns = stamp
        c = self.cfg
        # The step's widths go out whatever its solve gives: the fingers need no IK.
        width = squeezed_widths(chunk.gripper_width_m[h], c.grip_held_below_m, c.grip_squeeze_m)
        try:
            targets = self._bounded(self._step_targets(chunk, h), stamp)
            good = self._good
            result = self.retargeter.solve(targets, q_init=None if good is None else good[1].q)
        except BifrostError as err:
            return DueStep(stamp, width, None, err, False, what)
        if result.ok:
            self._good, self._good_stamp_ns = (targets, result), stamp
            return DueStep(stamp, width, result, None, False, what)
        self.held += 1
        err = _residual_error(result, "not executed, the last accepted reference is held")
        return DueStep(stamp, width, None if good is None else good[1], err, True, what)

    def _bounded(self, targets: np.ndarray, stamp_ns: int) -> np.ndarray:
        """The step's targets (K, 4, 4), moved toward the last accepted ones onto the bounds.

        One fraction α ∈ (0, 1] for the whole body, the largest that keeps every keypoint
        within its bounds: positions p_prev + α (p − p_prev), orientations slerp(R_prev, R, α).
        A blend of two whole-body poses is a pose the IK can meet; clipping each keypoint on
        its own would hand it an inconsistent set (a foot turned, the pelvis not).
        """
        if self._good is None:
            return targets
        prev = self._good[0]
        dt = max(stamp_ns - self._good_stamp_ns, 0) * 1e-9
        bound = np.minimum(
            self.gate.speeds_m_s * dt + self.cfg.gate.slack_m, self.cfg.max_step_lead_m
        )
        d = targets[:, :3, 3] - prev[:, :3, 3]
        dist = np.linalg.norm(d, axis=1)
        q_prev = quat_from_mat(prev[:, :3, :3])
        rel = quat_mul(quat_conj(q_prev), quat_from_mat(targets[:, :3, :3]))
        rel *= np.where(rel[:, :1] < 0, -1.0, 1.0)
        s = np.linalg.norm(rel[:, 1:], axis=1)
        angle = 2 * np.arctan2(s, rel[:, 0])
        max_angle = self._turn_rad_s * dt + self.cfg.turn_slack_rad
        alpha = min(
            1.0,
            float(np.min(bound / np.maximum(dist, 1e-12))),
            float(np.min(max_angle / np.maximum(angle, 1e-12))),
        )
        if alpha >= 1.0:
            return targets
        self.limited += 1
        out = targets.copy()
        out[:, :3, 3] = prev[:, :3, 3] + alpha * d
        half = 0.5 * alpha * angle
        axis = rel[:, 1:] / np.maximum(s, 1e-12)[:, None]
        out[:, :3, :3] = mat_from_quat(
            quat_mul(q_prev, np.c_[np.cos(half), np.sin(half)[:, None] * axis])
        )
        return out


class RetargetService:
    """One retargeter on the bus; :meth:`spin_once` is one turn of the main loop."""

    def __init__(self, cfg: RetargetConfig, bus: Bus):
        self.cfg = cfg
        self.bus = bus
        # Deployment: the chunk steps' solves (none in collection mode).
        self.executor = ChunkExecutor(cfg) if cfg.mode == "deployment" else None
        self.retargeter = (
            self.executor.retargeter if self.executor else make_retargeter(cfg.retargeter)
        )
        self._nominal = self.retargeter.q  # its warm start after a plain reset (36-D)
        self.ref_pub = bus.publisher(REFERENCE)
        self.low_pub = bus.publisher(LOWER_BODY)
        self.grip_pub = bus.publisher(GRIPPER_COMMAND)
        self._grip_width_m = np.full(2, np.nan)  # collection: last valid width per side [m]
        self._lock = threading.Lock()  # the keypoint callback (Zenoh's thread) vs. the heartbeat
        self.robot_states = StateGate(cfg.robot_source, ReferenceLimits())  # collection only
        if cfg.mode == "collection":
            # Frames are retargeted in Zenoh's callback thread as they arrive (in order, one
            # link): no hand-over to another thread on the keypoint → reference path.
            self.inputs = bus.subscriber(KEYPOINTS, callback=self._on_keypoints, newest_only=True)
            bus.subscriber(ROBOT_STATE, callback=self.robot_states.push)
            self.grippers = bus.subscriber(GRIPPER, callback=self.handle_gripper)
        else:
            self.inputs = bus.subscriber(ACTION_CHUNK)
        self.gate = (
            self.executor.gate if self.executor else KeypointGate(cfg.gate, cfg.num_keypoints)
        )
        self.errors: collections.Counter[str] = collections.Counter()
        self.last_error = ""
        self.solve_ms: collections.deque[float] = collections.deque(maxlen=500)
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=500)
        self.residual_mm: collections.deque[float] = collections.deque(maxlen=500)
        self.iterations: collections.deque[int] = collections.deque(maxlen=500)
        self.not_converged = 0
        self.flagged = 0
        self.published = 0
        self._dropped = 0  # deployment: the executor's dropped steps already counted
        self._last_input = 0.0  # monotonic [s]
        self._next_beat = 0.0  # monotonic [s]

    # ------------------------------------------------------------------ one frame
    def _flag(self, err: Exception, what: str) -> None:
        self.errors[type(err).__name__] += 1
        self.last_error = f"{what}: {type(err).__name__}: {err}"

    def _publish(self, stamp_ns: int, result: RetargetResult, what: str) -> None:
        self.ref_pub.put(reference_of(stamp_ns, result))
        self.low_pub.put(LowerBody(stamp_ns=stamp_ns, joint_pos=result.q_low))
        self.published += 1
        self.solve_ms.append(result.solve_time_s * 1e3)
        self.latency_ms.append((now_ns() - stamp_ns) * 1e-6)
        self.residual_mm.append(1e3 * float(np.max(result.pos_residual_m)))
        self.iterations.append(sum(result.iterations))
        self.not_converged += not result.converged
        if not result.ok:
            self.flagged += 1
            self._flag(_residual_error(result, "reference published flagged"), what)

    def _on_keypoints(self, msg: KeypointFrame) -> None:
        with self._lock:
            self.handle_keypoints(msg)

    def _new_demonstration(self) -> None:
        """Reset the retargeter: its nominal pose at the measured pelvis x, y and heading."""
        state = self.robot_states.latest(max_age_s=self.cfg.robot_state_max_age_s)
        if state is None or state.base_pos_m is None or state.base_quat is None:
            self.retargeter.reset()
            return
        r = mat_from_quat(state.base_quat)
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
        q = self._nominal.copy()
        q[0:2] = state.base_pos_m[:2]
        q[3:7] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)
        self.retargeter.reset(q)

    def handle_keypoints(self, msg: KeypointFrame) -> None:
        now = time.monotonic()
        gap = now - self._last_input if self._last_input else None
        self._last_input = now
        try:
            if gap is None or gap > self.cfg.reset_after_gap_s:
                if gap is not None:
                    log.info("keypoint gap of %.1f s: new demonstration", gap)
                self._new_demonstration()
            validate_keypoints(msg, self.gate.keypoints)  # lost keypoints carry no position to gate
            if self.cfg.gate.enabled and self.gate.check(msg, now_ns()):
                log.info(
                    "keypoints jumped and stayed for %.1f s: new demonstration segment",
                    self.cfg.gate.confirm_s,
                )
                self._new_demonstration()
            self._publish(msg.stamp_ns, self.retargeter.retarget(msg), f"keypoints seq {msg.seq}")
        except BifrostError as err:
            self._flag(err, f"keypoints seq {msg.seq}")

    def handle_gripper(self, msg: GripperState) -> None:
        """Collection: recorded or live widths become a gripper command with their stamp.

        A side whose driver is silent (``valid`` False) keeps its last valid width; nothing
        is published before both sides have had one.
        """
        valid = np.asarray(msg.valid, bool)
        self._grip_width_m[valid] = np.asarray(msg.width_m)[valid]
        if np.all(np.isfinite(self._grip_width_m)):
            c = self.cfg
            width = squeezed_widths(self._grip_width_m, c.grip_held_below_m, c.grip_squeeze_m)
            self.grip_pub.put(GripperCommand(stamp_ns=msg.stamp_ns, width_m=width))

    def handle_due_steps(self) -> None:
        """Deployment: solve and publish the chunk steps that fell due; drop past ones."""
        assert self.executor is not None  # deployment mode
        step = self.executor.due_step(now_ns())
        if self.executor.dropped > self._dropped:
            self.errors["StepDropped"] += self.executor.dropped - self._dropped
            self._dropped = self.executor.dropped
        if step is None:
            return
        self.grip_pub.put(GripperCommand(stamp_ns=step.stamp_ns, width_m=step.width_m))
        if step.error is not None:
            self.flagged += step.held
            self._flag(step.error, step.what)
        if step.result is not None:
            self._publish(step.stamp_ns, step.result, step.what)

    def spin_once(self, timeout_s: float = 0.05) -> None:
        if self.cfg.mode == "collection":
            time.sleep(timeout_s)  # keypoints are handled in the subscriber's callback
        else:
            try:
                chunk = self.inputs.latest(max_age_s=float("inf"))
            except BifrostError:
                chunk = None
            assert self.executor is not None  # deployment mode
            if isinstance(chunk, ActionChunk) and chunk is not self.executor.chunk:
                self.executor.new_chunk(chunk)
                self._last_input = time.monotonic()
            self.handle_due_steps()
            time.sleep(0.002)

    # ------------------------------------------------------------------ health
    def heartbeat(self) -> None:
        now = time.monotonic()
        if now < self._next_beat:
            return
        self._next_beat = now + self.cfg.heartbeat_period_s
        with self._lock:
            self._heartbeat()

    def _heartbeat(self) -> None:
        idle = not self._last_input or time.monotonic() - self._last_input > self.cfg.idle_after_s
        solve = np.asarray(self.solve_ms) if self.solve_ms else np.zeros(1)
        lat = np.asarray(self.latency_ms) if self.latency_ms else np.zeros(1)
        self.bus.heartbeat(
            "idle" if idle else "running",
            force=True,
            rates_hz={
                "input": self.inputs.rate.rate_hz(),
                "reference": self.ref_pub.rate.rate_hz(),
            },
            latencies_ms={
                "solve_p50": float(np.percentile(solve, 50)),
                "solve_p99": float(np.percentile(solve, 99)),
                "input_to_reference_p99": float(np.percentile(lat, 99)),
            },
            errors={**self.errors, **self.robot_states.rejected},
            last_error=self.last_error,
            info={
                "mode": self.cfg.mode,
                "retargeter": self.retargeter.name,
                "keypoints": self.cfg.num_keypoints,
                "published": self.published,
                "flagged": self.flagged,
                "not_converged": self.not_converged,
                "limited": self.executor.limited if self.executor else 0,
                "held": self.executor.held if self.executor else 0,
                "segments": self.gate.segments,
                "residual_max_mm_p99": float(np.percentile(self.residual_mm, 99))
                if self.residual_mm
                else 0.0,
                "iterations_mean": float(np.mean(self.iterations)) if self.iterations else 0.0,
            },
        )


def run(cfg: RetargetConfig, stop: threading.Event | None = None) -> None:
    """Run the service until ``stop`` is set (or SIGTERM/SIGINT in the main thread).

    Collection mode: each keypoint frame is decoded, gated, solved and published in
    Zenoh's callback thread as it arrives; this thread only sends the heartbeats.
    Deployment mode: chunks are decoded in Zenoh's thread and their steps solved in this
    one as they fall due. Either way two threads share the GIL; a 0.5 ms switch interval
    (Python's default is 5 ms) bounds how long the solving one waits for the other.
    """
    stop = stop_on_signals(stop)
    set_rt_priority(cfg.rt_priority, "retarget")  # before Zenoh starts its threads: they inherit it
    sys.setswitchinterval(0.0005)
    with Bus(cfg.bus, cfg.service_name) as bus:
        service = RetargetService(cfg, bus)
        log.info("retarget (%s, %s, K%d) up", cfg.mode, service.retargeter.name, cfg.num_keypoints)
        while not stop.is_set():
            try:
                service.spin_once()
            except (
                Exception
            ) as err:  # a bug must not take the service down; it is counted and logged
                service._flag(err, "internal")
                log.error("internal error:\n%s", traceback.format_exc())
            service.heartbeat()
