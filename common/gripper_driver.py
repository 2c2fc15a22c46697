"""Gripper motor drivers: one interface for the handheld grippers (capture) and the robot's.

A gripper is one position servo on a serial bus whose pinion drives the jaws' racks:
Dynamixel (Protocol 2.0, through ``dynamixel-sdk``) or Feetech STS/SCS (through the
official ``feetech-servo-sdk``, module ``scservo_sdk``), the servos of DIY UMI-style
grippers and LeRobot arms. Both SDKs are the optional extra ``grippers``.

A calibration file (JSON, written by ``python -m common.gripper_driver calibrate``) says
which servo it is (kind, port, baud, id, model number) and how its position maps to the
jaw opening (rack and pinion)::

    w(p) = w_closed + s · n_racks · pitch_m_per_rev · (p − p_closed) / ticks_per_rev
    s    = sign(p_open − p_closed)

``p`` is the present position [ticks], ``p_closed`` / ``p_open`` the positions measured with
the jaws fully closed / open, ``n_racks`` the racks the pinion drives (2: both jaws move,
1: one jaw), ``pitch_m_per_rev`` the rack travel per pinion revolution (π × the pinion's
pitch diameter) [m], ``w_closed`` the opening when closed [m]. A goal width is clipped to
[w(p_closed), w(p_open)] and inverted to ticks. A reading outside
[min(p_closed, p_open) − tolerance_ticks, max(...) + tolerance_ticks] raises
:class:`GripperRangeError`: no width is ever made up.

Control-table items used (Dynamixel X series; Feetech STS and SCS share addresses, STS is
little-endian, SCS big-endian)::

    item              Dynamixel           Feetech
    torque enable     64 (1 byte)         40 (1 byte)
    goal position     116 (4 bytes)       42 (2 bytes)
    present position  132 (4 bytes, s32)  56 (2 bytes, bit 15 = sign)
    model number      PING reply          PING, then 3 (2 bytes)

The servo must be in position control (the factory default of both). Errors, all
:class:`GripperError`: the port is missing or fails (:class:`GripperPortError`), the servo
does not answer (:class:`GripperSilentError`), it reports a fault or is another model
(:class:`GripperFaultError`), a reading is out of the calibrated range
(:class:`GripperRangeError`). :class:`GripperPoller` turns any of them into ``valid=False``
for that side. The simulated driver is chosen only by its name, ``sim``.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import termios
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common.bounds import Positive, check_bounds
from common.errors import BifrostError, ConfigError, NonFiniteError, ShapeError
from common.realtime import Ticker

__all__ = [
    "GripperCalibration",
    "GripperDriver",
    "GripperError",
    "GripperFaultError",
    "GripperPoller",
    "GripperPortError",
    "GripperRangeError",
    "GripperReading",
    "GripperSilentError",
    "SERVO_KINDS",
    "ServoBus",
    "ServoGripper",
    "SimGripper",
    "calibrate",
    "make_grippers",
]

INSTALL_HINT = "pip install 'bifrost[grippers]' (dynamixel-sdk, feetech-servo-sdk)"


class GripperError(BifrostError):
    """A gripper gives no width or takes no goal now; its side is ``valid=False``."""


class GripperPortError(GripperError):
    """The serial port is missing, cannot be opened, or failed (unplugged)."""


class GripperSilentError(GripperError):
    """The servo sends no (or a corrupt) status packet: off, wrong id, wrong baud."""


class GripperFaultError(GripperError):
    """The servo reports a hardware error, or is not the model the calibration names."""


class GripperRangeError(GripperError):
    """A position outside the calibrated stroke (slipped pinion, wrong servo, bad file)."""


@dataclass(frozen=True)
class _Protocol:
    """One servo family: its SDK module, packet handler argument and control table."""

    module: str
    packet_arg: float
    torque_addr: int
    goal_addr: int
    present_addr: int
    position_bytes: int


#: Servo kinds by name (the calibration file's ``kind``).
SERVO_KINDS: dict[str, _Protocol] = {
    "dynamixel": _Protocol("dynamixel_sdk", 2.0, 64, 116, 132, 4),
    "sts": _Protocol("scservo_sdk", 0, 40, 42, 56, 2),
    "scs": _Protocol("scservo_sdk", 1, 40, 42, 56, 2),
}


@dataclass(frozen=True)
class GripperCalibration:
    """Which servo a gripper is and how its position maps to the opening (module docstring).

    Attributes:
        kind: ``dynamixel``, ``sts`` or ``scs`` (:data:`SERVO_KINDS`).
        port: Serial device (prefer ``/dev/serial/by-id/...``, stable across reboots).
        baud: Bus baud rate [bit/s].
        servo_id: The servo's id on the bus.
        model_number: What the servo answered to PING at calibration; checked at open.
        closed_ticks, open_ticks: Positions fully closed / fully open [ticks].
        pitch_m_per_rev: Rack travel per pinion revolution [m].
        racks: Racks the pinion drives (1 or 2).
        ticks_per_rev: Encoder ticks per revolution (4096: Dynamixel X, Feetech STS).
        closed_width_m: Opening with the jaws closed [m].
        tolerance_ticks: How far past the calibrated stroke a reading may be [ticks].
        latency_timer_ms: The USB serial adapter's latency timer [ms] (FTDI's default 16;
            1 after ``echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer``); the
            SDKs wait 2 × this + 2 ms (+ the bytes' time) for a reply.
    """

    kind: str
    port: str
    baud: int
    servo_id: int
    model_number: int
    closed_ticks: int
    open_ticks: int
    pitch_m_per_rev: Positive[float]
    racks: int = 2
    ticks_per_rev: Positive[int] = 4096
    closed_width_m: float = 0.0
    tolerance_ticks: int = 8
    latency_timer_ms: int = 16

    def __post_init__(self) -> None:
        if self.kind not in SERVO_KINDS:
            raise ConfigError(f"servo kind {self.kind!r} is not valid; valid: {list(SERVO_KINDS)}")
        if not 0 <= self.servo_id <= 252:
            raise ConfigError(f"servo id {self.servo_id} is not in [0, 252]")
        if abs(self.open_ticks - self.closed_ticks) < 2 * self.tolerance_ticks + 1:
            raise ConfigError(
                f"open ({self.open_ticks}) and closed ({self.closed_ticks}) positions are "
                f"within {2 * self.tolerance_ticks} ticks: did the jaws move during calibration?"
            )
        check_bounds(self)
        if self.racks not in (1, 2):
            raise ConfigError(f"racks must be 1 or 2, got {self.racks}")

    @property
    def _m_per_tick(self) -> float:
        sign = 1.0 if self.open_ticks > self.closed_ticks else -1.0
        return sign * self.racks * self.pitch_m_per_rev / self.ticks_per_rev

    @property
    def open_width_m(self) -> float:
        """Opening with the jaws fully open [m]."""
        return self.closed_width_m + (self.open_ticks - self.closed_ticks) * self._m_per_tick

    def width_m(self, ticks: int) -> float:
        """Opening [m] at ``ticks``, clipped to the stroke within the tolerance.

        Raises:
            GripperRangeError: ``ticks`` is outside the stroke by more than the tolerance.
        """
        lo, hi = sorted((self.closed_ticks, self.open_ticks))
        if not lo - self.tolerance_ticks <= ticks <= hi + self.tolerance_ticks:
            raise GripperRangeError(
                f"{self.kind} servo {self.servo_id} on {self.port} reads {ticks} ticks, outside "
                f"its calibrated stroke [{lo}, {hi}] ± {self.tolerance_ticks}: recalibrate "
                "(python -m common.gripper_driver calibrate)"
            )
        ticks = min(max(ticks, lo), hi)
        return self.closed_width_m + (ticks - self.closed_ticks) * self._m_per_tick

    def ticks(self, width_m: float) -> int:
        """Goal position [ticks] of an opening [m], clipped to the calibrated stroke."""
        w = min(max(width_m, self.closed_width_m), self.open_width_m)
        return self.closed_ticks + round((w - self.closed_width_m) / self._m_per_tick)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> GripperCalibration:
        """Read a calibration file.

        Raises:
            ConfigError: missing, not JSON, or fields missing or invalid.
        """
        try:
            data = json.loads(Path(path).read_text())
            return cls(**data)
        except FileNotFoundError:
            raise ConfigError(
                f"gripper calibration {path} does not exist; write it with "
                "python -m common.gripper_driver calibrate"
            ) from None
        except (json.JSONDecodeError, TypeError) as err:
            raise ConfigError(f"gripper calibration {path} is not valid: {err}") from None


def _sdk(module: str) -> Any:
    try:
        if module == "dynamixel_sdk":
            import dynamixel_sdk as sdk  # pyright: ignore[reportMissingImports]
        else:
            import scservo_sdk as sdk  # pyright: ignore[reportMissingImports]
    except ImportError:
        raise ConfigError(f"the servo driver needs {module}: {INSTALL_HINT}") from None
    return sdk


class ServoBus:
    """One serial port and its SDK packet handler, shared by the servos on it; thread-safe.

    A transaction without a good status packet is tried ``retries`` more times before it
    raises :class:`GripperSilentError`. Each waits as the SDK does, 2 × its module global
    ``port_handler.LATENCY_TIMER`` [ms] + 2 ms + the bytes' time; opening a bus raises that
    global to ``latency_timer_ms`` (process-wide: the largest named wins). Input left over
    from a reply that came too late is dropped before each transaction (the Feetech SDK
    does not), so it is never read as the answer to the next. Feetech's SDK keeps the byte
    order in a module global too, so STS and SCS servos cannot be open at once in one
    process (ConfigError at open).
    """

    _feetech_open: collections.Counter[int] = collections.Counter()  # open buses by order

    def __init__(
        self, kind: str, port: str, baud: int, latency_timer_ms: int = 16, retries: int = 2
    ):
        if kind not in SERVO_KINDS:
            raise ConfigError(f"servo kind {kind!r} is not valid; valid: {list(SERVO_KINDS)}")
        self.kind, self.port, self.baud, self.retries = kind, port, baud, retries
        self.latency_timer_ms = latency_timer_ms
        self.proto = SERVO_KINDS[kind]
        self._feetech, self._order = self.proto.module == "scservo_sdk", int(self.proto.packet_arg)
        self._lock = threading.Lock()
        self._port: Any = None
        self._packet: Any = None
        self._sdk: Any = None
        self._users = 0

    def open(self) -> None:
        """Open the port (counted: each servo opens and closes it once).

        Raises:
            GripperPortError: no such port, or it cannot be opened.
            ConfigError: the SDK is missing or does not support ``baud``.
        """
        with self._lock:
            self._users += 1
            if self._port is not None:
                return
            sdk = _sdk(self.proto.module)
            if self._feetech and ServoBus._feetech_open[1 - self._order] > 0:
                self._users -= 1
                raise ConfigError("STS and SCS servos cannot be open at once (scservo_sdk)")
            ph = sdk.port_handler
            ph.LATENCY_TIMER = max(ph.LATENCY_TIMER, self.latency_timer_ms)
            port = sdk.PortHandler(self.port)
            try:
                port.openPort()
                ok = port.setBaudRate(self.baud)
            except (OSError, ValueError, termios.error) as err:  # SerialException: OSError
                self._users -= 1
                raise GripperPortError(f"cannot open gripper port {self.port}: {err}") from None
            if not ok:
                port.closePort()
                self._users -= 1
                raise ConfigError(f"{self.proto.module} does not support baud {self.baud}")
            self._port, self._packet, self._sdk = (
                port,
                sdk.PacketHandler(self.proto.packet_arg),
                sdk,
            )
            if self._feetech:
                ServoBus._feetech_open[self._order] += 1

    def close(self) -> None:
        with self._lock:
            self._users = max(0, self._users - 1)
            if self._users == 0 and self._port is not None:
                try:
                    self._port.closePort()
                except (OSError, termios.error):
                    pass
                self._port = self._packet = None
                if self._feetech:
                    ServoBus._feetech_open[self._order] -= 1

    def _call(self, servo_id: int, what: str, fn: Callable[[Any, Any], tuple]) -> tuple:
        """``fn(packet, port)`` → its (…, comm, error) tuple; raises on any failure."""
        with self._lock:
            if self._port is None:
                raise GripperPortError(f"gripper port {self.port} is not open")
            name = f"{self.kind} servo {servo_id} on {self.port}"
            for _ in range(1 + self.retries):
                try:
                    self._port.ser.reset_input_buffer()
                    *values, comm, error = fn(self._packet, self._port)
                except (OSError, ValueError, termios.error) as err:  # SerialException: OSError
                    self._port.is_using = False
                    raise GripperPortError(f"gripper port {self.port} failed: {err}") from None
                except IndexError:  # the SDK indexes a reply shorter than it asked for
                    self._port.is_using = False
                    raise GripperSilentError(f"{name} gave a short reply to {what}") from None
                if comm == self._sdk.COMM_SUCCESS:
                    break
            if comm != self._sdk.COMM_SUCCESS:
                raise GripperSilentError(
                    f"{name} gave no status to {what}: {self._packet.getTxRxResult(comm)} "
                    "(powered? id and baud as calibrated?)"
                )
            if error:
                raise GripperFaultError(
                    f"{name} reports error {error:#04x} to {what}: "
                    f"{self._packet.getRxPacketError(error)}"
                )
            return tuple(values)

    def ping(self, servo_id: int) -> int:
        """The servo's model number."""
        return self._call(servo_id, "PING", lambda pk, po: pk.ping(po, servo_id))[0]

    def torque(self, servo_id: int, on: bool) -> None:
        addr = self.proto.torque_addr
        self._call(
            servo_id, "torque", lambda pk, po: pk.write1ByteTxRx(po, servo_id, addr, int(on))
        )

    def position(self, servo_id: int) -> int:
        """Present position [ticks], signed."""
        addr = self.proto.present_addr
        if self.proto.position_bytes == 4:
            (raw,) = self._call(
                servo_id, "READ position", lambda pk, po: pk.read4ByteTxRx(po, servo_id, addr)
            )
            return raw - (1 << 32) if raw & (1 << 31) else raw
        (raw,) = self._call(
            servo_id, "READ position", lambda pk, po: pk.read2ByteTxRx(po, servo_id, addr)
        )
        return -(raw & 0x7FFF) if raw & 0x8000 else raw

    def goal(self, servo_id: int, ticks: int) -> None:
        addr = self.proto.goal_addr
        if self.proto.position_bytes == 4:
            raw = ticks & 0xFFFFFFFF
            self._call(servo_id, "goal", lambda pk, po: pk.write4ByteTxRx(po, servo_id, addr, raw))
        else:
            raw = (-ticks | 0x8000) if ticks < 0 else ticks
            self._call(servo_id, "goal", lambda pk, po: pk.write2ByteTxRx(po, servo_id, addr, raw))


class GripperDriver(Protocol):
    """One gripper: its opening read, and goal openings for a robot's gripper (what a driver
    provides: :class:`ServoGripper`, :class:`SimGripper`)."""

    def open(self) -> None:
        """Connect; raises a :class:`GripperError` when the gripper is not there."""
        ...

    def close(self) -> None:
        """Release (a servo's torque goes off if :meth:`set_goal_m` turned it on)."""
        ...

    def release(self) -> None:
        """Torque off, so that a hand moves the jaws (the handheld gripper)."""
        ...

    def width_m(self) -> float:
        """The measured opening [m]; raises a :class:`GripperError`, never guesses."""
        ...

    def set_goal_m(self, width_m: float) -> None:
        """Servo to an opening [m], clipped to the stroke; raises a :class:`GripperError`."""
        ...


class ServoGripper(GripperDriver):
    """A calibrated servo on a :class:`ServoBus`."""

    def __init__(self, calib: GripperCalibration, bus: ServoBus):
        self.calib, self.bus = calib, bus
        self._torque_on = False
        self._open = False

    def open(self) -> None:
        if self._open:
            return
        self.bus.open()
        try:
            model = self.bus.ping(self.calib.servo_id)
            if model != self.calib.model_number:
                raise GripperFaultError(
                    f"{self.calib.kind} servo {self.calib.servo_id} on {self.calib.port} is model "
                    f"{model}, the calibration says {self.calib.model_number}: another servo?"
                )
        except BaseException:
            self.bus.close()
            raise
        self._open = True

    def close(self) -> None:
        if not self._open:
            return
        try:
            if self._torque_on:
                self.release()
        except GripperError:
            pass
        finally:
            self._open = False
            self.bus.close()

    def release(self) -> None:
        self.bus.torque(self.calib.servo_id, False)
        self._torque_on = False

    def width_m(self) -> float:
        return self.calib.width_m(self.bus.position(self.calib.servo_id))

    def set_goal_m(self, width_m: float) -> None:
        if not self._torque_on:
            self.bus.torque(self.calib.servo_id, True)
            self._torque_on = True
        self.bus.goal(self.calib.servo_id, self.calib.ticks(width_m))


class SimGripper(GripperDriver):
    """A simulated gripper (name ``sim``): follows goals at once; without one, opens and
    closes on its own, ``period_s`` per cycle over [0, ``max_width_m``], like a hand."""

    def __init__(self, period_s: float = 4.0, phase: float = 0.0, max_width_m: float = 0.08):
        self.period_s, self.phase, self.max_width_m = period_s, phase, max_width_m
        self._goal_m: float | None = None

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def release(self) -> None:
        self._goal_m = None

    def width_m(self) -> float:
        if self._goal_m is not None:
            return self._goal_m
        s = 0.5 + 0.5 * math.sin(2 * math.pi * (time.time() / self.period_s + self.phase))
        return self.max_width_m * s

    def set_goal_m(self, width_m: float) -> None:
        self._goal_m = min(max(float(width_m), 0.0), self.max_width_m)


def make_grippers(specs: Sequence[str]) -> list[GripperDriver]:
    """The drivers of ``specs``, each ``sim`` or a calibration file; servos named on one
    port share its :class:`ServoBus`.

    Raises:
        ConfigError: an empty spec, a missing or bad file, one port at two bauds.
    """
    buses: dict[str, ServoBus] = {}
    drivers: list[GripperDriver] = []
    for i, spec in enumerate(specs):
        if spec == "sim":
            drivers.append(SimGripper(phase=0.25 * i))
            continue
        if not spec:
            raise ConfigError(
                "no gripper driver named: give a calibration file (python -m "
                "common.gripper_driver calibrate) or 'sim' for the simulated one"
            )
        calib = GripperCalibration.load(spec)
        bus = buses.setdefault(
            calib.port, ServoBus(calib.kind, calib.port, calib.baud, calib.latency_timer_ms)
        )
        if (bus.kind, bus.baud) != (calib.kind, calib.baud):
            raise ConfigError(f"{spec}: port {calib.port} is also named as {bus.kind}@{bus.baud}")
        drivers.append(ServoGripper(calib, bus))
    return drivers


@dataclass(frozen=True)
class GripperReading:
    """Both grippers' newest openings.

    Attributes:
        width_m: Openings (left, right) [m]; 0 where not valid.
        valid: False where the side's last read failed or is older than the max age.
        stamp_ns: Wall time of each side's last good read [ns] (0: none yet).
    """

    width_m: np.ndarray
    valid: np.ndarray
    stamp_ns: np.ndarray


@dataclass
class GripperPoller:
    """Reads every gripper and applies the newest goals, on its own thread at ``rate_hz``,
    so that a silent servo's timeouts never stall the caller's loop.

    Errors are counted by class name in :attr:`errors`; the side reads ``valid=False`` until
    a read succeeds again.
    """

    drivers: Sequence[GripperDriver]
    rate_hz: float = 100.0
    max_age_s: float = 0.1
    errors: collections.Counter[str] = field(default_factory=collections.Counter)
    last_error: str = ""

    def __post_init__(self) -> None:
        n = len(self.drivers)
        self._lock = threading.Lock()
        self._width = np.zeros(n)
        self._ok = np.zeros(n, dtype=bool)
        self._stamp = np.zeros(n, dtype=np.int64)
        self._goals: np.ndarray | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def set_goals(self, width_m: np.ndarray) -> None:
        """Goal openings [m] for every gripper, applied on the next cycle.

        Raises:
            ShapeError, NonFiniteError: not one finite width per gripper; nothing changes.
        """
        w = np.asarray(width_m, dtype=float)
        if w.shape != (len(self.drivers),):
            raise ShapeError(f"gripper goals have shape {w.shape}, expected ({len(self.drivers)},)")
        if not np.all(np.isfinite(w)):
            raise NonFiniteError("gripper goals hold NaN or inf; not applied")
        with self._lock:
            self._goals = w.copy()

    def poll_once(self) -> None:
        """One cycle: the pending goals written, every gripper read."""
        with self._lock:
            goals, self._goals = self._goals, None
        for i, d in enumerate(self.drivers):
            try:
                if goals is not None:
                    d.set_goal_m(float(goals[i]))
                w = d.width_m()
            except GripperError as err:
                self._count(err)
                with self._lock:
                    self._ok[i] = False
                continue
            with self._lock:
                self._width[i], self._ok[i], self._stamp[i] = w, True, time.time_ns()

    def _count(self, err: GripperError) -> None:
        self.errors[type(err).__name__] += 1
        self.last_error = str(err)

    def latest(self, now_ns: int) -> GripperReading:
        """The newest openings; a side older than ``max_age_s`` is not valid."""
        with self._lock:
            fresh = (now_ns - self._stamp) * 1e-9 <= self.max_age_s
            valid = self._ok & fresh & (self._stamp > 0)
            return GripperReading(np.where(valid, self._width, 0.0), valid, self._stamp.copy())

    def start(self) -> None:
        """Open every driver and start the thread.

        Raises:
            GripperError: a gripper is not there (the ones opened are closed again).
        """
        with contextlib.ExitStack() as opened:  # a failed open closes those already open
            for d in self.drivers:
                d.open()
                opened.callback(d.close)
            opened.pop_all()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="gripper-poller", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        # More than a period behind (read timeouts): skip ahead, no burst.
        ticker = Ticker(period, max_lag_s=period, spin_s=0.0)
        while not self._stop.is_set():
            self.poll_once()
            ticker.wait(self._stop)

    def stop(self) -> None:
        """Stop the thread and close every driver; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for d in self.drivers:
            d.close()


@dataclass(frozen=True)
class CalibrateConfig:
    """Calibrate one gripper: close it, open it, write the file its driver loads.

    Attributes:
        kind: Servo kind: ``dynamixel``, ``sts`` or ``scs``.
        port: Serial device of the servo bus.
        servo_id: The servo's id.
        baud: Bus baud rate [bit/s] (Dynamixel X default 57600, Feetech STS 1000000).
        pitch_m_per_rev: Rack travel per pinion revolution [m] (π × pitch diameter).
        racks: Racks the pinion drives (2: both jaws move, 1: one jaw).
        ticks_per_rev: Encoder ticks per revolution.
        closed_width_m: Opening with the jaws closed [m].
        latency_timer_ms: The USB serial adapter's latency timer [ms].
        output: Calibration file to write.
    """

    kind: str
    port: str
    output: Path
    pitch_m_per_rev: float
    servo_id: int = 1
    baud: int = 57600
    racks: int = 2
    ticks_per_rev: int = 4096
    closed_width_m: float = 0.0
    latency_timer_ms: int = 16


def calibrate(cfg: CalibrateConfig, wait: Callable[[str], object]) -> GripperCalibration:
    """Measure the closed and open positions with the torque off (moved by hand).

    Args:
        cfg: The servo and the gearing; the calibration holds every field but ``output``
            (:meth:`GripperCalibration.save` writes that file).
        wait: Called with an instruction ("close the jaws fully ...") and returns once the
            operator has done it (``input`` on the command line).

    Raises:
        GripperError: the servo is not there; ConfigError: the jaws did not move.
    """
    bus = ServoBus(cfg.kind, cfg.port, cfg.baud, cfg.latency_timer_ms)
    bus.open()
    try:
        model = bus.ping(cfg.servo_id)
        bus.torque(cfg.servo_id, False)
        wait("close the jaws fully, then press Enter")
        closed = bus.position(cfg.servo_id)
        wait("open the jaws fully, then press Enter")
        opened = bus.position(cfg.servo_id)
    finally:
        bus.close()
    given = {k: v for k, v in asdict(cfg).items() if k != "output"}  # every other field
    return GripperCalibration(**given, model_number=model, closed_ticks=closed, open_ticks=opened)


def _main() -> None:
    import tyro

    cfg = tyro.extras.subcommand_cli_from_dict(
        {"calibrate": CalibrateConfig}, description=(__doc__ or "").split("\n\n")[0]
    )
    try:
        calib = calibrate(cfg, wait=lambda text: input(f"{text} "))
    except BifrostError as err:
        raise SystemExit(f"calibrate: {type(err).__name__}: {err}") from None
    calib.save(cfg.output)
    print(
        f"closed {calib.closed_ticks} ticks, open {calib.open_ticks} ticks: stroke "
        f"{calib.closed_width_m * 1e3:.1f} to {calib.open_width_m * 1e3:.1f} mm "
        f"(check the open width with calipers); wrote {cfg.output}"
    )


if __name__ == "__main__":
    _main()
