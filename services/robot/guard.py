"""The command guard: the last check on every JointCommand before a backend applies it.

:meth:`CommandGuard.check` either rejects a command (it is never applied; the reason
is counted) or returns the command to apply, clamped:

- **rejected**, checked in this order, the first failing reason counted:
  ``estop`` (an e-stop is latched), ``foreign`` (``source`` is not ``controller_source``), ``stale``
  (``now − stamp_ns > max_age_s``), ``future`` (``stamp_ns − now > max_future_s``), ``sequence``
  (``seq`` not greater than the last accepted one; a controller that restarts at seq 1 is taken only
  once no fresh command of ``controller_source`` arrived for ``seq_reset_s``), ``contested`` (within
  ``contest_s`` of a ``sequence`` rejection, every command of ``controller_source`` is refused);
- **clamped**, counted by kind: ``q_limit`` (q_des into ``[POS_LOWER, POS_UPPER]``),
  ``kp``/``kd`` (capped per joint at ``kp_max``/``kd_max``), ``step`` (every
  ``|q_des − q_prev| ≤ max_step_rad``, q_prev the previously applied q_des, or the
  measured pose the bridge last gave :meth:`CommandGuard.set_reference`).

What the source and sequence checks can and cannot do: ``source`` and ``seq`` are
whatever the sender writes, so they stop replays, recordings and other services, not a
sender that deliberately claims ``controller_source``. A fresh command of that source
whose seq does not increase means two senders share the identity (one sender never
repeats a seq): it is rejected (``sequence``) and the identity is **contested** for
``contest_s``, during which the bridge trusts neither sender and its standby holds the
robot (:meth:`CommandGuard.contested`). A spoofer that writes the seq after the live
controller's gets that one command applied, inside the clamps (limits, gains, step),
before the live controller's repeat of the seq gives it away; after that at most one
per ``contest_s``. In the secured profile the router's ACL is what keeps anyone but the
controller's identity off the command key.

Stamps are the sender's wall clock (``time.time_ns()``), compared with the bridge's; the
controller host sits next to the robot. No bus in here: the bridge owns the
subscriptions and the locking, the guard is pure state and arithmetic.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, replace

import numpy as np

from common.bounds import NonNegative, Positive, check_bounds
from common.errors import ConfigError
from common.g1 import NUM_JOINTS, POS_LOWER, POS_UPPER
from common.messages import JointCommand

__all__ = ["CLAMP_KINDS", "CommandGuard", "GuardConfig", "REJECT_REASONS"]

REJECT_REASONS = ("estop", "foreign", "stale", "future", "sequence", "contested")
CLAMP_KINDS = ("q_limit", "kp", "kd", "step")

# Twice the TWIST2 tracker's gains (the sim's hold gains are the same); kd at least the
# controller's damping kd (2 N m s/rad on every joint).
_KP_MAX = (200, 200, 200, 300, 80, 80) * 2 + (300,) * 3 + (80, 80, 80, 80, 8, 8, 8) * 2
_KD_MAX = (4, 4, 4, 8, 4, 4) * 2 + (8,) * 3 + (10, 10, 10, 10, 2, 2, 2) * 2


@dataclass(frozen=True)
class GuardConfig:
    """Limits of the robot bridge's command guard (``--guard.*``).

    Attributes:
        controller_source: The only ``source`` whose commands are applied.
        max_age_s: A command stamped longer ago than this is stale [s].
        max_future_s: A command stamped further ahead of the bridge's clock than this is
            rejected [s] (clock offset and jitter between the controller host and the bridge).
        seq_reset_s: A seq that does not increase is taken as a controller restart only
            after no fresh command of ``controller_source`` (accepted or not) arrived for
            this long [s]: two senders interleaving never look like a restart.
        contest_s: After a ``sequence`` rejection (two senders claim the controller's
            identity), refuse every command of that identity for this long [s].
        kp_max: Stiffness cap per joint, SDK order [N m/rad]; the defaults are twice the
            TWIST2 tracker's gains (an mjlab-convention checkpoint with stiffer joints
            needs its own caps).
        kd_max: Damping cap per joint, SDK order [N m s/rad]; twice TWIST2's, and never
            below ``damping_kd``.
        max_step_rad: Largest change of any joint's q_des from the previously applied
            one, per command [rad].
        damping_kd: Joint damping of the bridge's own damping command (e-stop, command
            timeout), kp = 0 [N m s/rad].
        hold_timeout_s: With commands flowing, no accepted command for this long hands
            the robot to the bridge's standby (damping where it cannot hold) [s].
    """

    controller_source: str = "controller"
    max_age_s: Positive[float] = 0.05
    max_future_s: Positive[float] = 0.02
    seq_reset_s: Positive[float] = 0.5
    contest_s: Positive[float] = 1.0
    kp_max: NonNegative[tuple[float, ...]] = _KP_MAX
    kd_max: NonNegative[tuple[float, ...]] = _KD_MAX
    max_step_rad: Positive[float] = 0.5
    damping_kd: float = 2.0
    hold_timeout_s: Positive[float] = 0.1

    def __post_init__(self) -> None:
        if len(self.kp_max) != NUM_JOINTS or len(self.kd_max) != NUM_JOINTS:
            raise ConfigError(
                f"kp_max and kd_max need {NUM_JOINTS} values (SDK order), "
                f"got {len(self.kp_max)} and {len(self.kd_max)}"
            )
        check_bounds(self)
        if not 0 <= self.damping_kd <= min(self.kd_max):
            raise ConfigError(
                f"damping_kd must be in [0, min(kd_max) = {min(self.kd_max)}], got"
                f" {self.damping_kd}"
            )


class CommandGuard:
    """Rejects or clamps JointCommands (see the module docstring); not thread-safe.

    Args:
        cfg: The limits.
    """

    def __init__(self, cfg: GuardConfig | None = None):
        self.cfg = cfg or GuardConfig()
        self._kp_max = np.asarray(self.cfg.kp_max, float)
        self._kd_max = np.asarray(self.cfg.kd_max, float)
        self.estop = False
        #: Rejections by reason (``REJECT_REASONS``).
        self.rejected: collections.Counter[str] = collections.Counter()
        #: Clamps by kind (``CLAMP_KINDS``); one command can count under several.
        self.clamps: collections.Counter[str] = collections.Counter()
        #: Commands applied after at least one clamp.
        self.clamped = 0
        self.accepted = 0
        self._last_seq: int | None = None
        self._last_seen_ns = 0  # the last fresh command of controller_source, accepted or not
        self._contested_until_ns = 0
        self._q_prev: np.ndarray | None = None

    def set_reference(self, q: np.ndarray) -> None:
        """Make ``q`` [rad] the pose the next command's step is limited from.

        The bridge calls it with the measured pose whenever it applies its own command
        (damping) or has applied none yet.
        """
        self._q_prev = np.array(q, dtype=float)

    def check(self, cmd: JointCommand, now_ns: int) -> JointCommand | None:
        """The command to apply, clamped, or None when it is rejected.

        Args:
            cmd: A decoded JointCommand (shapes, finiteness and gain signs already checked).
            now_ns: The bridge's wall clock [ns] (``time.time_ns()``), the clock of ``stamp_ns``.
        """
        cfg = self.cfg
        reason = self._reject_reason(cmd, now_ns)
        if reason is not None:
            self.rejected[reason] += 1
            return None
        q = np.asarray(cmd.q_des, float)
        kp = np.asarray(cmd.kp, float)
        kd = np.asarray(cmd.kd, float)
        kinds = []
        q_lim = np.clip(q, POS_LOWER, POS_UPPER)
        if np.any(q_lim != q):
            kinds.append("q_limit")
        if np.any(kp > self._kp_max):
            kinds.append("kp")
            kp = np.minimum(kp, self._kp_max)
        if np.any(kd > self._kd_max):
            kinds.append("kd")
            kd = np.minimum(kd, self._kd_max)
        q_out = q_lim
        if self._q_prev is not None:
            q_out = np.clip(q_lim, self._q_prev - cfg.max_step_rad, self._q_prev + cfg.max_step_rad)
            if np.any(q_out != q_lim):
                kinds.append("step")
        self._last_seq = cmd.seq
        self._q_prev = q_out
        self.accepted += 1
        if not kinds:
            return cmd
        self.clamps.update(kinds)
        self.clamped += 1
        return replace(cmd, q_des=q_out, kp=kp, kd=kd)

    def _reject_reason(self, cmd: JointCommand, now_ns: int) -> str | None:
        cfg = self.cfg
        if self.estop:
            return "estop"
        if cmd.source != cfg.controller_source:
            return "foreign"
        age_s = (now_ns - cmd.stamp_ns) * 1e-9
        if age_s > cfg.max_age_s:
            return "stale"
        if -age_s > cfg.max_future_s:
            return "future"
        quiet = (now_ns - self._last_seen_ns) * 1e-9 >= cfg.seq_reset_s
        self._last_seen_ns = now_ns
        if now_ns < self._contested_until_ns:
            return "contested"
        if self._last_seq is not None and cmd.seq <= self._last_seq and not quiet:
            self._contested_until_ns = now_ns + int(cfg.contest_s * 1e9)
            return "sequence"
        return None

    def contested(self, now_ns: int) -> bool:
        """Two senders claimed the controller's identity less than ``contest_s`` ago."""
        return now_ns < self._contested_until_ns

    def clamps_text(self) -> str:
        """``"q_limit=N,kp=N,kd=N,step=N"`` for the heartbeat."""
        return ",".join(f"{k}={self.clamps[k]}" for k in CLAMP_KINDS)
