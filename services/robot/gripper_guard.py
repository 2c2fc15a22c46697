"""The gripper guard: the last check on every GripperCommand before a backend applies it.

The same philosophy as the joint :class:`~services.robot.guard.CommandGuard`:
:meth:`GripperGuard.check` either rejects a command (never applied, the reason counted)
or returns the widths to apply, clamped.

- **rejected**, in this order, the first failing reason counted: ``estop`` (the bridge's
  e-stop is latched), ``foreign`` (``source`` is not ``sender``), ``stale``
  (``now − stamp_ns > max_age_s``), ``future`` (``stamp_ns − now > max_future_s``);
- **clamped** (counted in :attr:`GripperGuard.clamped`): each width into
  ``[0, max_width_m]``.

NaN and inf never get this far: :func:`~common.messages.decode` rejects them, and a
:class:`~common.messages.GripperCommand` cannot be built with them.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from common.bounds import Positive, check_bounds
from common.messages import GripperCommand
from world.gripper import STROKE_M

__all__ = ["GRIPPER_REJECT_REASONS", "GripperGuard", "GripperGuardConfig"]

GRIPPER_REJECT_REASONS = ("estop", "foreign", "stale", "future")


@dataclass(frozen=True)
class GripperGuardConfig:
    """Limits of the robot bridge's gripper guard (``--gripper-guard.*``).

    Attributes:
        sender: The only ``source`` whose gripper commands are applied (the retarget
            service publishes them).
        max_age_s: A command stamped longer ago than this is stale [s]. Collection-mode
            commands carry the capture stamp of the widths (latency-corrected, so already
            some tens of ms old on arrival); deployment-mode ones the chunk step's time.
        max_future_s: A command stamped further ahead of the bridge's clock than this is
            rejected [s]; the retarget host's clock offset, as the controller allows for
            references.
        max_width_m: Largest jaw opening applied [m] (the UMI gripper's stroke).
    """

    sender: str = "retarget"
    max_age_s: Positive[float] = 0.25
    max_future_s: Positive[float] = 0.2
    max_width_m: Positive[float] = STROKE_M

    def __post_init__(self) -> None:
        check_bounds(self)


class GripperGuard:
    """Rejects or clamps GripperCommands (see the module docstring); not thread-safe.

    Args:
        cfg: The limits.
    """

    def __init__(self, cfg: GripperGuardConfig | None = None):
        self.cfg = cfg or GripperGuardConfig()
        #: Rejections by reason (``GRIPPER_REJECT_REASONS``).
        self.rejected: collections.Counter[str] = collections.Counter()
        #: Commands applied after their widths were clamped.
        self.clamped = 0
        self.accepted = 0

    def check(self, cmd: GripperCommand, now_ns: int, estop: bool) -> np.ndarray | None:
        """The widths (left, right) [m] to apply, clamped, or None when rejected.

        Args:
            cmd: A decoded GripperCommand (shape and finiteness already checked).
            now_ns: The bridge's wall clock [ns], the clock of ``stamp_ns``.
            estop: The bridge's e-stop is latched.
        """
        reason = self._reject_reason(cmd, now_ns, estop)
        if reason is not None:
            self.rejected[reason] += 1
            return None
        width = np.asarray(cmd.width_m, float)
        out = np.clip(width, 0.0, self.cfg.max_width_m)
        self.clamped += bool(np.any(out != width))
        self.accepted += 1
        return out

    def _reject_reason(self, cmd: GripperCommand, now_ns: int, estop: bool) -> str | None:
        if estop:
            return "estop"
        if cmd.source != self.cfg.sender:
            return "foreign"
        age_s = (now_ns - cmd.stamp_ns) * 1e-9
        if age_s > self.cfg.max_age_s:
            return "stale"
        if -age_s > self.cfg.max_future_s:
            return "future"
        return None
