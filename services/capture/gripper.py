"""``gripper`` source: the handheld UMI grippers' openings from their servos.

Each gripper's servo serves as its encoder (torque off, the hand moves the jaws), read
through :mod:`common.gripper_driver` (Dynamixel Protocol 2.0 or Feetech STS/SCS, calibrated
with ``python -m common.gripper_driver calibrate``). A side whose driver fails (missing
port, silent servo, reading outside the calibrated stroke) or has no reading newer than
``max_age_s`` is ``valid=False`` with width 0, never a made-up width; with neither side
valid nothing is published. The simulated gripper runs only when named: ``sim``.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.errors import BifrostError, DeviceError
from common.gripper_driver import GripperError, GripperPoller, ServoGripper, make_grippers
from common.messages import GripperState
from common.topics import GRIPPER
from services.capture.source import Emission, Source, register_source

__all__ = ["GripperConfig", "GripperSource"]


@dataclass(frozen=True)
class GripperConfig:
    """Settings of the ``gripper`` source.

    Attributes:
        left: The left gripper: its calibration file, or ``sim``; required.
        right: The right gripper, likewise.
        rate_hz: How often the servos are read [Hz].
        latency_s: Calibrated encoder latency subtracted from stamps [s].
        max_age_s: A side without a good reading for this long is ``valid=False`` [s].
    """

    left: str = ""
    right: str = ""
    rate_hz: float = 100.0
    latency_s: float = 0.0
    max_age_s: float = 0.1


@register_source("gripper", GripperConfig)
class GripperSource(Source[GripperConfig]):
    """Both grippers' openings as one GripperState per poll."""

    def __init__(self, cfg: GripperConfig | None = None):
        super().__init__(cfg)
        self.poller: GripperPoller | None = None

    def connect(self) -> None:
        """Open both grippers and release their torque.

        Raises:
            ConfigError: a side names no driver, or its calibration file is bad.
            DeviceError: a gripper is not there (the message says which and why).
        """
        if self.poller is not None:
            return
        drivers = make_grippers([self.cfg.left, self.cfg.right])
        poller = GripperPoller(drivers, self.cfg.rate_hz, self.cfg.max_age_s)
        try:
            for d in drivers:
                d.open()
                d.release()
            poller.start()
        except GripperError as err:
            poller.stop()
            raise DeviceError(f"gripper: {err}") from err
        self.poller = poller
        self.state = "running"

    def probe(self) -> list[tuple[str, str]]:
        """Each side's servo (kind, id, port, baud, file) opened, pinged and closed."""
        out = []
        for side, spec in (("left", self.cfg.left), ("right", self.cfg.right)):
            name = f"{side} gripper {spec!r}"
            try:
                (driver,) = make_grippers([spec])
                if isinstance(driver, ServoGripper):
                    c = driver.calib
                    name = (
                        f"{side} gripper: {c.kind} servo {c.servo_id} on {c.port} at {c.baud} "
                        f"baud ({spec})"
                    )
                driver.open()
                driver.close()
            except BifrostError as err:
                out.append((name, f"{type(err).__name__}: {err}"))
                continue
            out.append((name, "ok"))
        return out

    def disconnect(self) -> None:
        if self.poller is not None:
            self.poller.stop()
            self.poller = None
        self.state = "disconnected"

    def poll(self, now_ns: int) -> list[Emission]:
        if self.poller is None:
            raise DeviceError("the gripper source is not connected")
        reading = self.poller.latest(now_ns)
        self.errors.update(self.poller.errors)
        self.last_error = self.poller.last_error or self.last_error
        self.state = "running" if reading.valid.all() else "no device"
        if not reading.valid.any():
            return []
        stamp = int(reading.stamp_ns[reading.valid].min()) - int(self.cfg.latency_s * 1e9)
        msg = GripperState(stamp_ns=max(0, stamp), width_m=reading.width_m, valid=reading.valid)
        return [Emission(GRIPPER, msg)]
