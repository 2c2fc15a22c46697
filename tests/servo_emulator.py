"""An emulated servo on a pseudo-terminal, speaking the real wire protocols, for the
gripper driver tests (the real SDKs talk to it through the pty's device path).

- Dynamixel Protocol 2.0: ``FF FF FD 00 | id | len_l len_h | inst | params | crc_l crc_h``,
  ``len`` counting inst + params + CRC, CRC-16 (polynomial 0x8005, initial value 0, not
  reflected) over everything before it, byte stuffing (``FF FF FD`` → ``FF FF FD FD``) in
  inst + params. Status: instruction 0x55, then an error byte, then the parameters.
- Feetech (STS little-endian, SCS big-endian): ``FF FF | id | len | inst | params | chk``,
  ``len`` = params + 2, ``chk`` = ~(id + len + inst + params) & 0xFF. Status: the error
  byte in place of the instruction.

PING, READ and WRITE on a 256-byte control table; a goal position written with the torque
on moves the present position there at once (an ideal servo).
"""

from __future__ import annotations

import os
import select
import threading
import tty
from typing import Literal

from common.gripper_driver import SERVO_KINDS

PING, READ, WRITE = 1, 2, 3
DXL_HEADER = b"\xff\xff\xfd\x00"


def crc16(data: bytes) -> int:
    """Dynamixel Protocol 2.0 CRC-16 (poly 0x8005, init 0, MSB first)."""
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    return payload.replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def unstuff(payload: bytes) -> bytes:
    return payload.replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


class ServoEmulator:
    """One servo of ``kind`` (``dynamixel``, ``sts``, ``scs``) on a fresh pty.

    Attributes:
        path: The pty's device path, what the SDK opens.
        silent: When True the servo receives but never answers (powered off, say).
        error: Error byte put in every status packet (0: none).
    """

    def __init__(self, kind: str, servo_id: int = 1, model: int = 1200, position: int = 2048):
        self.kind, self.servo_id, self.model = kind, servo_id, model
        self.proto = SERVO_KINDS[kind]
        self.order: Literal["little", "big"] = "big" if kind == "scs" else "little"
        self.table = bytearray(256)
        if kind != "dynamixel":
            self.table[3:5] = model.to_bytes(2, self.order)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.silent = False
        self.error = 0
        self.packets = 0
        self.set_position(position)
        self._buf = b""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{kind}-emulator", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ control table
    def _get(self, addr: int, size: int) -> int:
        return int.from_bytes(self.table[addr : addr + size], self.order)

    def set_position(self, ticks: int) -> None:
        """Put the jaws at ``ticks`` (moved by hand)."""
        size = self.proto.position_bytes
        raw = ticks & 0xFFFFFFFF if size == 4 else ((-ticks | 0x8000) if ticks < 0 else ticks)
        self.table[self.proto.present_addr : self.proto.present_addr + size] = raw.to_bytes(
            size, self.order
        )

    @property
    def torque(self) -> bool:
        return bool(self.table[self.proto.torque_addr])

    @property
    def goal(self) -> int:
        return self._get(self.proto.goal_addr, self.proto.position_bytes)

    def _write(self, addr: int, data: bytes) -> None:
        self.table[addr : addr + len(data)] = data
        goal, size = self.proto.goal_addr, self.proto.position_bytes
        if self.torque and addr <= goal < addr + len(data):
            present = self.proto.present_addr
            self.table[present : present + size] = self.table[goal : goal + size]

    def _execute(self, inst: int, params: bytes) -> bytes:
        """The status parameters of one instruction."""
        if inst == PING:
            return self.model.to_bytes(2, "little") + b"\x2e" if self.kind == "dynamixel" else b""
        if inst == READ:
            if self.kind == "dynamixel":
                addr, size = (
                    int.from_bytes(params[:2], "little"),
                    int.from_bytes(params[2:4], "little"),
                )
            else:
                addr, size = params[0], params[1]
            return bytes(self.table[addr : addr + size])
        if inst == WRITE:
            if self.kind == "dynamixel":
                self._write(int.from_bytes(params[:2], "little"), params[2:])
            else:
                self._write(params[0], params[1:])
            return b""
        raise ValueError(f"instruction {inst} is not emulated")

    # ------------------------------------------------------------ wire
    def _next_packet(self) -> tuple[int, int, bytes] | None:
        """(id, instruction, params) of the next whole packet in the buffer, checksum good."""
        while True:
            if self.kind == "dynamixel":
                start = self._buf.find(DXL_HEADER)
                if start < 0 or len(self._buf) < start + 7:
                    return None
                buf = self._buf[start:]
                length = int.from_bytes(buf[5:7], "little")
                if len(buf) < 7 + length:
                    return None
                packet, self._buf = buf[: 7 + length], buf[7 + length :]
                if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
                    continue
                body = unstuff(packet[7:-2])
                return packet[4], body[0], body[1:]
            start = self._buf.find(b"\xff\xff")
            if start < 0 or len(self._buf) < start + 4:
                return None
            buf = self._buf[start:]
            length = buf[3]
            if len(buf) < 4 + length:
                return None
            packet, self._buf = buf[: 4 + length], buf[4 + length :]
            if (~sum(packet[2:-1])) & 0xFF != packet[-1]:
                continue
            return packet[2], packet[4], packet[5:-1]

    def _status(self, params: bytes) -> bytes:
        sid = self.servo_id
        if self.kind == "dynamixel":
            body = stuff(bytes([0x55, self.error]) + params)
            head = DXL_HEADER + bytes([sid]) + (len(body) + 2).to_bytes(2, "little")
            packet = head + body
            return packet + crc16(packet).to_bytes(2, "little")
        body = bytes([sid, len(params) + 2, self.error]) + params
        return b"\xff\xff" + body + bytes([(~sum(body)) & 0xFF])

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.02)
                if not ready:
                    continue
                self._buf += os.read(self.master, 4096)
            except OSError:
                return
            while (packet := self._next_packet()) is not None:
                sid, inst, params = packet
                self.packets += 1
                if sid != self.servo_id or self.silent:
                    continue
                reply = self._status(self._execute(inst, params))
                try:
                    os.write(self.master, reply)
                except OSError:
                    return

    def unplug(self) -> None:
        """The adapter is pulled out: the pty's master side closes."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self.master)
        self.master = -1

    def close(self) -> None:
        if self.master >= 0:
            self.unplug()
        os.close(self.slave)
