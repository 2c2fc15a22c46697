"""The inference service: wrist images + robot state -> latency-matched, decoded action chunks.

Loop (absolute deadlines, one prediction every ``executed_steps`` keypoint steps), after
one prediction on blank inputs (:meth:`PolicyService.warm_up`):

1. Take the newest left/right robot wrist images and robot state, each younger than
   ``max_obs_age_s`` (on arrival and by stamp); refuse otherwise, with the reason in the
   heartbeat. The observation time is the left image's stamp.
2. q_low history: the 15 lower-body joints at the image stamp and the two step periods
   before it (latency matching: time-aligned observation), interpolated linearly. By
   default (``q_low_source`` ``reference``) they are the joints of the references the
   controller tracks then (each in effect ``robot_action_s`` after its stamp): the
   training data's q_low is the retargeter's, and the robot's tracking errors (a leaning
   pelvis, knees off their reference's) make a history no demonstration shows.
   ``robot``: the robot states' measured joints, the paper's encoders. With no
   reference in effect, the robot states'.
3. Predict the relative chunk and decode it (eq. rel_decode) into pelvis-referenced
   targets against the keypoints the robot tracks at the observation time: the forward
   kinematics of the newest :class:`~common.messages.Reference` in effect by then (stamped
   at or before t_obs − robot_action_s, at most ``max_obs_age_s`` before that), in its
   pelvis frame, and that reference's root as the chunk's pelvis (whose tilt the
   pelvis's heading-frame rotation is read against, :mod:`services.policy.action`). This
   is the frame the training data encodes the actions in (each row's query pose is the
   forward kinematics of its SKR reference): a chunk decoded against the *measured*
   keypoints instead would start from the robot's tracking error (a leaning pelvis shifts
   the feet by centimetres in the pelvis frame) and every chunk boundary would command
   that error as a step of the feet. With no reference in effect (the first chunk of a
   run, before the retarget service published one) the chunk is decoded against the
   robot's measured keypoints and placed at its measured pelvis (counted as
   ``measured_frame``).
4. Bound: each target position stays within the policy's ``keypoint_box`` (where the
   training chunks put that keypoint, in the query-time pelvis frame) widened by
   ``workspace_margin_m``; a step moved onto it counts as ``clamped_steps``. Chunks decoded
   against the tracked reference integrate a policy's errors, and the box keeps them
   where the demonstrations went.
5. Schedule: step h is due at t_obs + (h+1) dt and sent robot_action_s earlier; steps
   already past when the chunk is ready are dropped. ``step_stamps_ns`` carries the send
   times; a consumer executes a chunk until a newer one arrives.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import numpy as np
import torch

from common.bus import Bus
from common.errors import BifrostError, StaleError
from common.g1 import LOWER_BODY_INDICES, layout
from common.geometry import interp_linear, mat_from_quat, quat_from_mat, transform
from common.lifecycle import stop_on_signals
from common.messages import ActionChunk, CameraFrame, Reference, RobotState, now_ns
from common.realtime import Ticker
from common.topics import ACTION_CHUNK, REFERENCE, ROBOT_CAMERA, ROBOT_STATE
from services.policy.action import decode_chunk
from services.policy.config import ServiceConfig
from services.policy.dataset import decode_image
from services.policy.latency import LatencyCalibration, history_stamps_ns, schedule_steps

__all__ = ["ObservationError", "PolicyService", "robot_fk", "run"]

#: (29 joint angles [rad]) -> (K, 4, 4) keypoint poses in the pelvis frame.
FK = Callable[[np.ndarray], np.ndarray]


class ObservationError(BifrostError):
    """The observation cannot be used (images not a pair, history missing, chunk late)."""


def robot_fk(num_keypoints: int) -> FK:
    """Keypoint FK of the G1 (Pinocchio) in the pelvis frame of a joint configuration (the
    root pose cancels)."""
    from common.kinematics import G1Kinematics

    kin = G1Kinematics()
    kps = layout(num_keypoints)

    def fk(joints: np.ndarray) -> np.ndarray:
        q = kin.configuration(joints, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        return kin.keypoint_poses_in_pelvis(q, kps)

    return fk


def pelvis_world(state: RobotState) -> tuple[np.ndarray, np.ndarray]:
    """The pelvis pose in the world: the simulator's true base, else (0, IMU orientation)."""
    if state.base_pos_m is not None and state.base_quat is not None:
        return np.asarray(state.base_pos_m), np.asarray(state.base_quat)
    return np.zeros(3), np.asarray(state.imu_quat)


class PolicyService:
    """Builds observations, runs the policy, publishes chunks.

    Args:
        cfg: Service config.
        policy: A loaded :class:`~services.policy.diffusion.DiffusionPolicy` (default: from
            ``cfg.checkpoint``), or any object with its ``cfg``, ``eval()`` and
            ``sample(images, q_low, steps=, generator=)``. A policy whose
            ``takes_observation_time`` is true is also given ``t_obs_ns=`` (the observation
            time [ns]): an oracle that answers from a recorded demonstration.
        fk: Keypoint FK (default: :func:`robot_fk`).
        calibration: Latencies (default: ``cfg.calibration`` or zeros).
        clock: The time [ns] that observation ages and the chunk schedule are taken
            against (default: the wall clock, :func:`~common.messages.now_ns`; a lockstep
            evaluation passes the simulator's, advanced by the wall time spent predicting).
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        policy=None,
        fk: FK | None = None,
        calibration: LatencyCalibration | None = None,
        clock: Callable[[], int] = now_ns,
    ):
        from services.policy.train import load_policy, resolve_device

        self.cfg = cfg
        self.clock = clock
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        self.device = resolve_device(cfg.device)
        self.policy = (policy or load_policy(cfg.checkpoint, self.device)).eval()
        self.pcfg = self.policy.cfg
        self.fk = fk or robot_fk(self.pcfg.num_keypoints)
        self.cal = calibration or (
            LatencyCalibration.load(cfg.calibration) if cfg.calibration else LatencyCalibration()
        )
        self.steps = cfg.inference_steps or self.pcfg.inference_steps
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self._states: collections.deque[RobotState] = collections.deque(maxlen=400)
        self._references: collections.deque[Reference] = collections.deque(maxlen=400)
        self._lock = threading.Lock()
        self.stats = {
            "chunks": 0,
            "refused": 0,
            "dropped_steps": 0,
            "measured_frame": 0,
            "clamped_steps": 0,
        }
        self.last_inference_ms = float("nan")

    def on_state(self, state: RobotState) -> None:
        with self._lock:
            self._states.append(state)

    def on_reference(self, ref: Reference) -> None:
        """A reference the controller tracks (the retarget service's, or a stand-in's)."""
        with self._lock:
            self._references.append(ref)

    def _references_in_effect(self, first_ns: int, last_ns: int) -> list[Reference]:
        """The references the controller tracked from ``first_ns`` to ``last_ns`` (observation
        times, shifted by ``robot_action_s``), the one in effect at ``first_ns`` included,
        oldest first; none older than ``max_obs_age_s`` before the first."""
        shift_ns = int(round(self.cal.robot_action_s * 1e9))
        oldest_ns = first_ns - shift_ns - int(round(self.cfg.max_obs_age_s * 1e9))
        with self._lock:
            refs = [r for r in self._references if oldest_ns <= r.stamp_ns <= last_ns - shift_ns]
        refs.sort(key=lambda r: r.stamp_ns)
        before = [r for r in refs if r.stamp_ns <= first_ns - shift_ns]
        return refs[len(before) - 1 :] if before else refs

    def query_frame(self, t_obs_ns: int, state: RobotState) -> tuple[np.ndarray, np.ndarray]:
        """The keypoints (K, 4, 4) in their pelvis frame that a chunk observed at
        ``t_obs_ns`` is decoded against, and that pelvis frame in the world (4, 4): the
        reference in effect at ``t_obs_ns`` (module docstring, step 3), else the robot's
        measured keypoints and pelvis."""
        live = self._references_in_effect(t_obs_ns, t_obs_ns)
        if live:
            ref = live[-1]
            joints, root_pos, root_quat = ref.joint_pos, ref.root_pos_m, ref.root_quat
        else:
            self.stats["measured_frame"] += 1
            root_pos, root_quat = pelvis_world(state)
            joints = state.q
        return self.fk(np.asarray(joints)), transform(root_pos, mat_from_quat(root_quat))

    def q_low_history(self, t_obs_ns: int, state: RobotState) -> np.ndarray:
        """(q_low_history, 15) lower-body joints [rad] at the history stamps (module
        docstring, step 2), from ``cfg.q_low_source``: the references in effect then, or
        the robot states (also when no reference is in effect)."""
        t_hist = history_stamps_ns(t_obs_ns, self.pcfg.q_low_history, self.pcfg.step_dt_s)
        refs = (
            self._references_in_effect(int(t_hist[0]), t_obs_ns)
            if self.cfg.q_low_source == "reference"
            else []
        )
        if refs:
            shift_ns = int(round(self.cal.robot_action_s * 1e9))
            stamps = np.array([r.stamp_ns + shift_ns for r in refs], np.int64)
            joints = np.stack([np.asarray(r.joint_pos) for r in refs])
        else:
            with self._lock:
                states = sorted(self._states or [state], key=lambda s: s.stamp_ns)
            stamps = np.array([s.stamp_ns for s in states], np.int64)
            joints = np.stack([np.asarray(s.q) for s in states])
        return interp_linear(
            (stamps - t_obs_ns) * 1e-9,
            joints[:, list(LOWER_BODY_INDICES)],
            (t_hist - t_obs_ns) * 1e-9,
        )

    # ------------------------------------------------------------------ one prediction
    def predict(self, left: CameraFrame, right: CameraFrame, state: RobotState) -> ActionChunk:
        """One chunk from an observation (raises StaleError / ObservationError to refuse)."""
        now = self.clock()
        t_obs = (
            left.stamp_ns - int(self.cal.camera_s * 1e9)
            if self.cfg.correct_camera_stamps
            else left.stamp_ns
        )
        for what, stamp in (
            ("left image", t_obs),
            ("right image", right.stamp_ns),
            ("robot state", state.stamp_ns),
        ):
            age = (now - stamp) * 1e-9
            if age > self.cfg.max_obs_age_s:
                raise StaleError(f"{what} (by stamp)", age, self.cfg.max_obs_age_s)
        skew = abs(left.stamp_ns - right.stamp_ns) * 1e-9
        if skew > self.cfg.max_pair_skew_s:
            raise ObservationError(
                f"left/right images are {skew * 1e3:.1f} ms apart "
                f"(max {self.cfg.max_pair_skew_s * 1e3:.1f} ms); not a synchronized pair"
            )
        q_hist = self.q_low_history(t_obs, state)
        size = self.pcfg.image_size
        images = np.stack([decode_image(left, size), decode_image(right, size)]).transpose(
            0, 3, 1, 2
        )
        timed = {"t_obs_ns": t_obs} if getattr(self.policy, "takes_observation_time", False) else {}
        t0 = time.perf_counter()
        actions = (
            self.policy.sample(
                torch.from_numpy(np.ascontiguousarray(images))[None].to(self.device),
                torch.from_numpy(q_hist).float()[None].to(self.device),
                steps=self.steps,
                generator=self.gen,
                **timed,
            )[0]
            .double()
            .cpu()
            .numpy()
        )
        self.last_inference_ms = (time.perf_counter() - t0) * 1e3
        current, pelvis = self.query_frame(t_obs, state)
        targets, widths = decode_chunk(current, actions, pelvis[:3, :3], self.pcfg.action_frame)
        sched = schedule_steps(
            t_obs, self.pcfg.horizon, self.pcfg.step_dt_s, self.clock(), self.cal.robot_action_s
        )
        self.stats["dropped_steps"] += sched.dropped
        if len(sched.keep) == 0:
            raise ObservationError(
                f"chunk ready after all {self.pcfg.horizon} steps were due "
                f"(inference {self.last_inference_ms:.0f} ms); lower inference_steps"
            )
        keep = sched.keep
        pos = targets[keep, :, :3, 3]
        box = self.policy.keypoint_box
        if box is not None:
            margin = self.cfg.workspace_margin_m
            bounded = np.clip(pos, box[:, 0] - margin, box[:, 1] + margin)
            self.stats["clamped_steps"] += int(np.any(bounded != pos, axis=(1, 2)).sum())
            pos = bounded
        return ActionChunk(
            stamp_ns=t_obs,
            pos_m=pos,
            quat=quat_from_mat(targets[keep, :, :3, :3]),
            gripper_width_m=widths[keep],
            step_stamps_ns=sched.send_ns,
            pelvis_pos_m=pelvis[:3, 3].copy(),
            pelvis_quat=quat_from_mat(pelvis[:3, :3]),
        )

    def warm_up(self) -> None:
        """One prediction on blank inputs, its chunk discarded: a model's first forward
        pass allocates its buffers and picks its kernels (on a CPU, about a second: most of
        a chunk's steps), and without it the first chunk's steps would mostly be past, and
        dropped, when it is ready. It draws from a generator of its own: the chunks that
        follow are those of a service without it. A policy that takes the observation time
        (the evaluation's oracle) has no model to warm."""
        if getattr(self.policy, "takes_observation_time", False):
            return
        p = self.pcfg
        images = torch.zeros(
            (1, 2, 3, p.image_size, p.image_size), dtype=torch.uint8, device=self.device
        )
        q_low = torch.zeros((1, p.q_low_history, len(LOWER_BODY_INDICES)), device=self.device)
        gen = torch.Generator(device=self.device).manual_seed(0)
        self.policy.sample(images, q_low, steps=self.steps, generator=gen)

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event | None = None, max_chunks: int | None = None) -> None:
        stop = stop_on_signals(stop)
        cfg = self.cfg
        self.warm_up()
        with Bus(cfg.bus, cfg.service) as bus:
            # Right frames are kept a few deep so the left frame gets its own pair's partner:
            # reading both "latest" separately can straddle the arrival of a new pair.
            right_frames: collections.deque[CameraFrame] = collections.deque(maxlen=8)
            left_sub = bus.subscriber(ROBOT_CAMERA, newest_only=True, side="left")
            right_sub = bus.subscriber(
                ROBOT_CAMERA, callback=right_frames.append, newest_only=True, side="right"
            )
            state_sub = bus.subscriber(ROBOT_STATE, callback=self.on_state)
            bus.subscriber(REFERENCE, callback=self.on_reference)
            pub = bus.publisher(ACTION_CHUNK)
            errors: collections.Counter[str] = collections.Counter()
            last_error, state_name = "", "starting"
            # An inference that overran the period re-anchors the deadline.
            ticker = Ticker(cfg.executed_steps * self.pcfg.step_dt_s, max_lag_s=0.0, spin_s=0.0)
            while not stop.is_set():
                try:
                    left = left_sub.latest(cfg.max_obs_age_s)
                    right_sub.latest(
                        cfg.max_obs_age_s
                    )  # raises StaleError when the right camera is silent
                    right = min(list(right_frames), key=lambda f: abs(f.stamp_ns - left.stamp_ns))
                    state = state_sub.latest(cfg.max_obs_age_s)
                    chunk = self.predict(left, right, state)
                    pub.put(chunk)
                    self.stats["chunks"] += 1
                    state_name, last_error = "running", ""
                except StaleError as err:
                    state_name, last_error = "stale", f"observation refused: {err}"
                    errors[type(err).__name__] += 1
                    self.stats["refused"] += 1
                except ObservationError as err:
                    state_name, last_error = "refused", f"observation refused: {err}"
                    errors[type(err).__name__] += 1
                    self.stats["refused"] += 1
                bus.heartbeat(
                    state_name,
                    force=True,
                    last_error=last_error,
                    errors=dict(errors),
                    rates_hz={
                        "chunks": pub.rate.rate_hz(),
                        "robot_state": state_sub.rate.rate_hz(),
                        "camera_left": left_sub.rate.rate_hz(),
                    },
                    latencies_ms={"inference": self.last_inference_ms},
                    info={
                        **self.stats,
                        "executed_steps": cfg.executed_steps,
                        "ddim_steps": self.steps,
                    },
                )
                if max_chunks is not None and self.stats["chunks"] >= max_chunks:
                    break
                ticker.wait(stop)


def run(cfg: ServiceConfig) -> None:
    PolicyService(cfg).run()
