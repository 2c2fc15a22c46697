"""``gripper`` source: UMI gripper widths from encoder drivers (serial or simulated).

Serial line protocol of the gripper board (ASCII, 115200 baud 8N1, device → host, one
line per encoder reading at ≥ 100 Hz)::

    $GRW,<seq>,<width_um>,<status>*<CS>\\r\\n

- ``seq``: 0…65535 wrapping counter (a jump means lost lines; counted, not fatal).
- ``width_um``: jaw opening in micrometres, integer ≥ 0.
- ``status``: 0 ok, 1 calibrating, 2 fault (motor or encoder); others reserved.
- ``CS``: two hex digits, XOR of every byte between ``$`` and ``*`` (as NMEA).

Host → device: ``$GRZ*<CS>\\r\\n`` zeroes the encoder with the jaws closed.
A line with a bad checksum, a bad field or a non-zero status yields no width; a driver
without a good line for ``max_age_s`` reports its side ``valid=False``.
"""

from __future__ import annotations

import math
import os
import termios
import time
import tty
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError
from common.messages import GripperState
from common.topics import GRIPPER
from services.capture.source import DeviceError, Emission, Source, register_source

__all__ = [
    "GripperConfig",
    "GripperDriver",
    "GripperSource",
    "SerialGripperDriver",
    "SimGripperDriver",
    "checksum",
    "format_line",
    "parse_line",
]


def checksum(body: bytes) -> int:
    cs = 0
    for b in body:
        cs ^= b
    return cs


def format_line(seq: int, width_um: int, status: int = 0) -> bytes:
    """One protocol line (what the gripper board sends)."""
    body = f"GRW,{seq % 65536},{int(width_um)},{int(status)}".encode()
    return b"$" + body + b"*" + f"{checksum(body):02X}".encode() + b"\r\n"


def parse_line(line: bytes) -> tuple[int, float, int]:
    """(seq, width [m], status) of one line.

    Raises:
        DeviceError: malformed line or bad checksum (the message says which).
    """
    line = line.strip()
    if not line.startswith(b"$") or b"*" not in line:
        raise DeviceError(
            f"gripper line {line[:40]!r} is not of the form $GRW,seq,width_um,status*CS"
        )
    body, _, cs = line[1:].rpartition(b"*")
    try:
        want = int(cs, 16)
    except ValueError:
        raise DeviceError(f"gripper line {line[:40]!r} has a non-hex checksum") from None
    if checksum(body) != want:
        raise DeviceError(
            f"gripper line {line[:40]!r} fails its checksum ({checksum(body):02X} != {want:02X})"
        )
    parts = body.split(b",")
    if len(parts) != 4 or parts[0] != b"GRW":
        raise DeviceError(f"gripper line {line[:40]!r}: expected 4 fields GRW,seq,width_um,status")
    try:
        seq, width_um, status = int(parts[1]), int(parts[2]), int(parts[3])
    except ValueError:
        raise DeviceError(f"gripper line {line[:40]!r} has a non-integer field") from None
    if width_um < 0:
        raise DeviceError(f"gripper width {width_um} um is negative")
    return seq, width_um * 1e-6, status


class GripperDriver(ABC):
    """One gripper's encoder."""

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def read(self) -> tuple[float, int] | None:
        """(width [m], stamp [ns]) of the newest good reading, or None if there is none yet."""


class SimGripperDriver(GripperDriver):
    """A gripper that opens and closes on its own (``period_s`` [s] per cycle)."""

    def __init__(self, period_s: float = 4.0, phase: float = 0.0, max_width_m: float = 0.08):
        self.period_s, self.phase, self.max_width_m = period_s, phase, max_width_m

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self) -> tuple[float, int]:
        now = time.time_ns()
        s = 0.5 + 0.5 * math.sin(2 * math.pi * (now * 1e-9 / self.period_s + self.phase))
        return self.max_width_m * s, now


class SerialGripperDriver(GripperDriver):
    """The line protocol above on a serial port (a tty; no pyserial needed)."""

    def __init__(self, port: str, baud: int = 115200):
        self.port, self.baud = port, baud
        self._fd: int | None = None
        self._buf = b""
        self._latest: tuple[float, int] | None = None
        self.last_seq: int | None = None
        self.lost_lines = 0
        self.bad_lines = 0
        self.faults = 0

    def open(self) -> None:
        if self._fd is not None:
            return
        try:
            fd = os.open(self.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as err:
            raise DeviceError(f"cannot open gripper port {self.port}: {err.strerror}") from None
        if os.isatty(fd):
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.baud}", None)
            if speed is None:
                os.close(fd)
                raise ConfigError(f"baud rate {self.baud} is not supported by termios")
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        self._fd = fd

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _open_fd(self) -> int:
        if self._fd is None:
            raise DeviceError(f"gripper port {self.port} is not open")
        return self._fd

    def zero(self) -> None:
        """Ask the board to zero its encoder (jaws closed)."""
        os.write(self._open_fd(), b"$GRZ*" + f"{checksum(b'GRZ'):02X}".encode() + b"\r\n")

    def read(self) -> tuple[float, int] | None:
        while True:
            try:
                chunk = os.read(self._open_fd(), 4096)
            except BlockingIOError:
                break
            except OSError as err:
                raise DeviceError(f"gripper port {self.port} failed: {err.strerror}") from None
            if not chunk:
                break
            self._buf += chunk
        now = time.time_ns()
        *lines, self._buf = self._buf.split(b"\n")
        for line in lines:
            if not line.strip():
                continue
            try:
                seq, width, status = parse_line(line)
            except DeviceError:
                self.bad_lines += 1
                continue
            if self.last_seq is not None:
                self.lost_lines += (seq - self.last_seq - 1) % 65536
            self.last_seq = seq
            if status != 0:
                self.faults += 1
                continue
            self._latest = (width, now)
        return self._latest


def make_driver(spec: str, index: int) -> GripperDriver:
    """``sim`` or ``serial:/dev/ttyUSB0[@115200]``."""
    if spec == "sim":
        return SimGripperDriver(phase=0.25 * index)
    if spec.startswith("serial:"):
        port, _, baud = spec[len("serial:") :].partition("@")
        return SerialGripperDriver(port, int(baud) if baud else 115200)
    raise ConfigError(
        f"gripper driver {spec!r} is not valid; valid: sim, serial:/dev/ttyXXX[@baud]"
    )


@dataclass(frozen=True)
class GripperConfig:
    """Settings of the ``gripper`` source.

    Attributes:
        left: Driver of the left gripper: ``sim`` or ``serial:/dev/ttyUSB0[@115200]``.
        right: Driver of the right gripper.
        latency_s: Calibrated encoder latency subtracted from stamps [s].
        max_age_s: A side without a good reading for this long is ``valid=False`` [s].
    """

    left: str = "sim"
    right: str = "sim"
    latency_s: float = 0.0
    max_age_s: float = 0.1


@register_source("gripper", GripperConfig)
class GripperSource(Source):
    """Both grippers' widths as one GripperState per poll."""

    def __init__(self, cfg: GripperConfig | None = None):
        super().__init__()
        self.cfg = cfg or GripperConfig()
        self.drivers = [make_driver(self.cfg.left, 0), make_driver(self.cfg.right, 1)]
        self._last = np.zeros(2)

    def connect(self) -> None:
        for d in self.drivers:
            d.open()
        self.state = "running"

    def disconnect(self) -> None:
        for d in self.drivers:
            d.close()
        self.state = "disconnected"

    def poll(self, now_ns: int) -> list[Emission]:
        widths, valid, stamps = self._last.copy(), np.zeros(2, dtype=bool), []
        for i, d in enumerate(self.drivers):
            try:
                reading = d.read()
            except DeviceError as err:
                self.count_error(err)
                continue
            if reading is not None and (now_ns - reading[1]) * 1e-9 <= self.cfg.max_age_s:
                widths[i], valid[i] = reading[0], True
                stamps.append(reading[1])
        self._last = widths
        self.state = "running" if valid.all() else "no device"
        if not valid.any():
            return []
        stamp = max(0, min(stamps) - int(self.cfg.latency_s * 1e9))
        return [Emission(GRIPPER, GripperState(stamp_ns=stamp, width_m=widths, valid=valid))]
