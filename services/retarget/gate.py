"""The plausibility gate of human keypoint frames, ahead of SKR (collection mode).

A frame passes when its stamp is plausible and no keypoint moved faster than a human
can since the last accepted frame:

- stamp − t_recv ≤ ``future_tolerance_s`` (else :class:`~common.errors.FutureStampError`)
  and t_recv − stamp ≤ ``max_age_s`` (else :class:`~common.errors.StaleStampError`);
- ‖p_k − p_k,last‖ ≤ v_k · Δt + ``slack_m`` for every keypoint k (else
  :class:`KeypointJumpError`), with Δt = min(max(Δstamp, Δt_recv), Δt_recv +
  ``future_tolerance_s``): taken from the stamps, but never shorter than the receive-time
  difference and never longer than it by more than the stamp tolerance, so a skewed
  stamp can neither shrink nor stretch the bound;
- the stamp is newer than the last accepted frame's (else
  :class:`~common.errors.OutOfOrderError`). A frame that both jumped and is out of order
  (a second sender racing the good one) counts as the jump.

A jump that persists is a re-calibration or a tracker re-centring, not a glitch: frames
that all fail against the last accepted one but pass against each other, consecutively
(any frame that passes against the accepted track breaks the run), for at least
``confirm_frames`` frames spanning ``confirm_s``, are taken as the start of a new
demonstration segment (:meth:`KeypointGate.check` returns True; the caller resets SKR).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.bounds import NonNegative, check_bounds
from common.errors import ConfigError, OutOfOrderError, RetargetError
from common.g1 import Keypoint, layout
from common.messages import KeypointFrame, check_stamp_window

__all__ = ["GateConfig", "KeypointGate", "KeypointJumpError"]


class KeypointJumpError(RetargetError):
    """A keypoint moved faster than a human can since the last accepted frame (a tracker glitch)."""


@dataclass(frozen=True)
class GateConfig:
    """Bounds of :class:`KeypointGate`.

    Speed bounds are peak human speeds with a margin: the pelvis ≤ 3 m/s (a jog; teleoperated
    walking stays under 1.5 m/s), a swinging foot or knee ≤ 5 m/s (a walking swing foot
    peaks at about 2.5–3× the walking speed, ~4 m/s at 1.4 m/s), a hand ≤ 10 m/s (the
    fastest punches and throws reach ~10 m/s). A 5 m glitch in one 90 Hz frame is 450 m/s.

    Attributes:
        enabled: Apply the gate (off: every decodable frame goes to SKR, as before).
        future_tolerance_s: A stamp may lead the receiver's clock by this much [s].
        max_age_s: A stamp may lag the receiver's clock by this much [s] (replays of old
            keypoints onto a live stack are older).
        pelvis_speed_m_s: Speed bound of the pelvis keypoint [m/s].
        leg_speed_m_s: Speed bound of the feet and knees [m/s].
        hand_speed_m_s: Speed bound of the TCPs [m/s].
        slack_m: Added to every displacement bound: tracker noise [m].
        confirm_s: A persistent jump is a new segment after this long [s].
        confirm_frames: ... and at least this many consecutive agreeing frames.
    """

    enabled: bool = True
    future_tolerance_s: NonNegative[float] = 0.2
    max_age_s: NonNegative[float] = 1.0
    pelvis_speed_m_s: NonNegative[float] = 3.0
    leg_speed_m_s: NonNegative[float] = 5.0
    hand_speed_m_s: NonNegative[float] = 10.0
    slack_m: NonNegative[float] = 0.05
    confirm_s: NonNegative[float] = 0.3
    confirm_frames: int = 5

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.confirm_frames < 1:
            raise ConfigError(f"confirm_frames must be >= 1, got {self.confirm_frames}")

    def speeds_m_s(self, keypoints: tuple[Keypoint, ...]) -> np.ndarray:
        """(K,) speed bound of each keypoint of a layout [m/s]."""
        hands = (Keypoint.LEFT_TCP, Keypoint.RIGHT_TCP)
        return np.array(
            [
                self.pelvis_speed_m_s
                if kp is Keypoint.PELVIS
                else self.hand_speed_m_s
                if kp in hands
                else self.leg_speed_m_s
                for kp in keypoints
            ]
        )


@dataclass(frozen=True)
class _Sample:
    pos_m: np.ndarray
    stamp_ns: int
    recv_ns: int


class KeypointGate:
    """Stamp and speed checks of one keypoint stream; :meth:`check` once per frame."""

    def __init__(self, cfg: GateConfig, num_keypoints: int):
        self.cfg = cfg
        self.keypoints = layout(num_keypoints)
        self.speeds_m_s = cfg.speeds_m_s(self.keypoints)
        self._last: _Sample | None = None
        self._run: list[_Sample] = []
        self.segments = 0

    def _jump(self, ref: _Sample, new: _Sample) -> str:
        """'' when ``new`` is within the speed bounds of ``ref``; else what moved too fast."""
        recv_dt = max(new.recv_ns - ref.recv_ns, 0) * 1e-9
        dt = min(
            max((new.stamp_ns - ref.stamp_ns) * 1e-9, recv_dt),
            recv_dt + self.cfg.future_tolerance_s,
        )
        dist = np.linalg.norm(new.pos_m - ref.pos_m, axis=1)
        over = dist > self.speeds_m_s * dt + self.cfg.slack_m
        if not over.any():
            return ""
        k = int(np.argmax(np.where(over, dist, -1.0)))
        return (
            f"{self.keypoints[k].value} moved {dist[k]:.2f} m in {dt * 1e3:.1f} ms "
            f"(bound {self.speeds_m_s[k]:.1f} m/s + {self.cfg.slack_m * 1e3:.0f} mm)"
        )

    def check(self, frame: KeypointFrame, recv_ns: int) -> bool:
        """Accept ``frame`` received at ``recv_ns`` (the receiver's clock) [ns], or raise.

        Returns:
            True when the frame confirms a persistent jump: it starts a new segment.

        Raises:
            FutureStampError, StaleStampError, OutOfOrderError: the stamp is implausible.
            KeypointJumpError: a keypoint moved faster than its bound (not yet confirmed).
        """
        cfg = self.cfg
        check_stamp_window(
            "keypoint frame", frame.stamp_ns, recv_ns, cfg.future_tolerance_s, cfg.max_age_s
        )
        new = _Sample(np.asarray(frame.pos_m, dtype=float), int(frame.stamp_ns), int(recv_ns))
        last = self._last
        why = "" if last is None else self._jump(last, new)
        if not why:
            if last is not None and new.stamp_ns <= last.stamp_ns:
                raise OutOfOrderError(
                    f"keypoint frame stamped {(last.stamp_ns - new.stamp_ns) * 1e-6:.1f} ms "
                    "before the last accepted one"
                )
            self._last = new
            self._run.clear()
            return False
        if self._run and (new.stamp_ns <= self._run[-1].stamp_ns or self._jump(self._run[-1], new)):
            self._run.clear()
        self._run.append(new)
        run = self._run
        assert last is not None  # a jump is only measured against a last frame
        if (
            len(run) >= cfg.confirm_frames
            and (run[-1].stamp_ns - run[0].stamp_ns) * 1e-9 >= cfg.confirm_s
            and new.stamp_ns > last.stamp_ns
        ):
            self._last = new
            self._run = []
            self.segments += 1
            return True
        raise KeypointJumpError(f"{why}; not a human motion, frame dropped")
