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

The servo runs in its own process (``python tests/servo_emulator.py KIND ID MODEL``), as a
real one runs on its own chip: in the test's process it would wait for the GIL while the
SDK busy-waits for its reply, and miss the SDK's 34 ms reply timeout on a loaded machine.
:class:`ServoEmulator` starts it and drives it over its stdin/stdout (one JSON line each).
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import tty
from pathlib import Path
from typing import Any, Literal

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


class _Servo:
    """One servo of ``kind`` (``dynamixel``, ``sts``, ``scs``) on a fresh pty (in the
    emulator's process).

    Attributes:
        path: The pty's device path, what the SDK opens.
        silent: When True the servo receives but never answers (powered off, say).
        error: Error byte put in every status packet (0: none).
    """

    def __init__(self, kind: str, servo_id: int, model: int, position: int = 2048):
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
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


def _serve(kind: str, servo_id: int, model: int) -> None:
    """The emulator process: the servo on its thread, commands on stdin."""
    servo = _Servo(kind, servo_id, model)
    print(json.dumps({"path": servo.path}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd["op"]
        if op == "position":
            servo.set_position(cmd["ticks"])
        elif op == "silent":
            servo.silent = cmd["value"]
        elif op == "poke":
            servo.table[cmd["addr"]] = cmd["value"]
        elif op == "unplug":
            servo.unplug()
        elif op == "quit":
            break
        print(json.dumps({"torque": servo.torque, "goal": servo.goal}), flush=True)
    servo.unplug()
    os.close(servo.slave)


class ServoEmulator:
    """Starts and drives one emulated servo process (the test's side).

    Attributes:
        path: The pty's device path, what the SDK opens.
    """

    def __init__(self, kind: str, servo_id: int = 1, model: int = 1200):
        self.kind, self.servo_id, self.model = kind, servo_id, model
        self.proc = subprocess.Popen(
            [sys.executable, __file__, kind, str(servo_id), str(model)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
        )
        self.path: str = self._reply()["path"]

    def _reply(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line, "the servo emulator exited"
        return json.loads(line)

    def _send(self, **cmd: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._reply()

    def set_position(self, ticks: int) -> None:
        """Put the jaws at ``ticks`` (moved by hand)."""
        self._send(op="position", ticks=ticks)

    def set_silent(self, value: bool) -> None:
        """True: the servo receives but never answers (powered off, say)."""
        self._send(op="silent", value=value)

    def poke(self, addr: int, value: int) -> None:
        """Write one control-table byte directly (state an earlier user left)."""
        self._send(op="poke", addr=addr, value=value)

    @property
    def torque(self) -> bool:
        return self._send(op="state")["torque"]

    @property
    def goal(self) -> int:
        return self._send(op="state")["goal"]

    def unplug(self) -> None:
        """The adapter is pulled out: the pty's master side closes."""
        self._send(op="unplug")

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


if __name__ == "__main__":
    _serve(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
