"""The `unitree` backend against a second DDS participant on loopback playing the G1.

The fake robot is this file run as a script (``python tests/test_unitree_bridge.py
fake-robot ...``), a separate process with its own CycloneDDS participant: it publishes
``rt/lowstate`` at 500 Hz, serves the MotionSwitcher RPC (CheckMode / ReleaseMode), and
checks every ``rt/lowcmd`` it receives — CRC (recomputed with the SDK's bit-by-bit
algorithm over the SDK's pack format, not with our code), ``mode_pr``, ``mode_machine``
copied from its LowState, motor enable flags — and reports a JSON summary on stdout.

Discovery is confined to loopback: ``lo`` only, multicast off, peer 127.0.0.1, a random
domain id per test. Without CycloneDDS the DDS tests skip, naming the install script.
"""

from __future__ import annotations

import json
import math
import os
import random
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
INSTALL = "deploy/install_cyclonedds.sh"
NUM_JOINTS = 29
HG_MOTORS = 35

# What the fake robot publishes (SDK motor order); slots 29..34 carry junk that must not leak.
STATE_Q = [0.01 * (i + 1) for i in range(NUM_JOINTS)] + [99.0] * (HG_MOTORS - NUM_JOINTS)
STATE_DQ = [-0.02 * (i + 1) for i in range(NUM_JOINTS)] + [99.0] * (HG_MOTORS - NUM_JOINTS)
STATE_TAU = [0.5 * (i + 1) for i in range(NUM_JOINTS)] + [99.0] * (HG_MOTORS - NUM_JOINTS)
STATE_QUAT = [0.9, 0.1, 0.2, 0.3]  # (w, x, y, z), deliberately not normalized (float32 on the wire)
STATE_GYRO = [0.1, -0.2, 0.3]
STATE_ACC = [0.05, -0.04, 9.81]

# cyclonedds' types.array/sequence fields are Sequences at run time, which pyright reads as the
# marker classes (see services/robot/unitree_idl.py): the lines that iterate or assign them carry
# a pyright ignore ("cyclonedds array").

# The SDK's C layout of a unitree_hg LowCmd for the CRC (unitree_sdk2py/utils/crc.py).
SDK_HG_LOWCMD_FMT = "<2B2x" + "B3x5fI" * 35 + "5I"


def sdk_crc_words(words) -> int:
    """unitree_sdk2py's CRC (``_crc_py``): poly 0x04C11DB7, init 0xFFFFFFFF, MSB-first per word."""
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for word in words:
        bit = 1 << 31
        for _ in range(32):
            crc = ((crc << 1) & 0xFFFFFFFF) ^ (poly if crc & 0x80000000 else 0)
            if word & bit:
                crc ^= poly
            bit >>= 1
    return crc


def sdk_lowcmd_crc(cmd) -> int:
    values = [cmd.mode_pr, cmd.mode_machine]
    for m in cmd.motor_cmd:
        values += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, m.reserve]
    values += list(cmd.reserve) + [cmd.crc]
    packed = struct.pack(SDK_HG_LOWCMD_FMT, *values)
    words = [int.from_bytes(packed[i : i + 4], "little") for i in range(0, len(packed) - 4, 4)]
    return sdk_crc_words(words)


def loopback_uri() -> str:
    return (
        "<CycloneDDS><Domain Id='any'><General><Interfaces><NetworkInterface name='lo'/>"
        "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery>"
        "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30"
        "</MaxAutoParticipantIndex><Peers><Peer Address='127.0.0.1'/></Peers></Discovery>"
        "</Domain></CycloneDDS>"
    )


# ============================================================================ the fake G1


def fake_robot_main(domain: int, mode_machine: int, initial_mode: str, rate_hz: float) -> None:
    from cyclonedds.core import Listener
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from common.realtime import Ticker
    from services.robot import unitree_idl as idl

    lock = threading.Lock()
    rec = {
        "cmds": 0,
        "bad": [],
        "cmds_before_release": 0,
        "checks": 0,
        "releases": 0,
        "last": None,
        "states": 0,
        "mode": initial_mode,
        "paused": False,
        # Over every LowCmd, per motor: the extremes of q, kp, kd, the largest |q| change
        # from the previous LowCmd, and the distinct kp of motor 0 (values as float32).
        "q_min": None,
        "q_max": None,
        "kp_max": None,
        "kd_max": None,
        "step_max": None,
        "kp0": [],
    }

    def on_cmd(reader) -> None:
        for cmd in reader.take(64):
            if not isinstance(cmd, idl.LowCmd_):
                continue
            problems = []
            if cmd.crc != sdk_lowcmd_crc(cmd):
                problems.append(f"crc {cmd.crc:#x} != {sdk_lowcmd_crc(cmd):#x}")
            if cmd.mode_pr != 0:
                problems.append(f"mode_pr {cmd.mode_pr}")
            if cmd.mode_machine != mode_machine:
                problems.append(f"mode_machine {cmd.mode_machine} != {mode_machine}")
            motors = list(cmd.motor_cmd)  # pyright: ignore[reportArgumentType]  # cyclonedds array
            modes = [m.mode for m in motors]
            if modes != [1] * NUM_JOINTS + [0] * (HG_MOTORS - NUM_JOINTS):
                problems.append(f"motor modes {modes}")
            if any(m.dq != 0 or m.tau != 0 for m in motors):
                problems.append("dq/tau not zero")
            with lock:
                rec["cmds"] += 1
                if rec["mode"]:
                    rec["cmds_before_release"] += 1
                if problems:
                    rec["bad"].append(problems)
                last = {k: [getattr(m, k) for m in motors] for k in ("q", "kp", "kd")}
                if rec["last"] is not None:
                    step = [abs(a - b) for a, b in zip(last["q"], rec["last"]["q"], strict=True)]
                    rec["step_max"] = (
                        step if rec["step_max"] is None else list(map(max, rec["step_max"], step))
                    )
                for key, k, fn in (
                    ("q_min", "q", min),
                    ("q_max", "q", max),
                    ("kp_max", "kp", max),
                    ("kd_max", "kd", max),
                ):
                    rec[key] = last[k] if rec[key] is None else list(map(fn, rec[key], last[k]))
                if last["kp"][0] not in rec["kp0"]:
                    rec["kp0"].append(last["kp"][0])
                rec["last"] = last

    def on_request(reader) -> None:
        for req in reader.take(16):
            if not isinstance(req, idl.Request_):
                continue
            api = req.header.identity.api_id
            with lock:
                if api == 1003:  # ReleaseMode
                    rec["releases"] += 1
                    rec["mode"] = ""
                    data = ""
                else:  # CheckMode
                    rec["checks"] += 1
                    data = json.dumps({"form": "0", "name": rec["mode"]})
            resp_writer.write(
                idl.Response_(
                    header=idl.ResponseHeader_(
                        identity=idl.RequestIdentity_(id=req.header.identity.id, api_id=api),
                        status=idl.ResponseStatus_(code=0 if api in (1001, 1003) else 3203),
                    ),
                    data=data,
                    binary=[],  # pyright: ignore[reportArgumentType]  # cyclonedds array
                )
            )

    dp = DomainParticipant(domain)
    state_writer = DataWriter(dp, Topic(dp, "rt/lowstate", idl.LowState_))
    resp_writer = DataWriter(dp, Topic(dp, "rt/api/motion_switcher/response", idl.Response_))
    readers = [  # kept referenced: a collected DataReader is deleted
        DataReader(
            dp, Topic(dp, "rt/lowcmd", idl.LowCmd_), listener=Listener(on_data_available=on_cmd)
        ),
        DataReader(
            dp,
            Topic(dp, "rt/api/motion_switcher/request", idl.Request_),
            listener=Listener(on_data_available=on_request),
        ),
    ]

    state = idl.default_lowstate()
    state.mode_machine = mode_machine
    for i, m in enumerate(state.motor_state):  # pyright: ignore[reportArgumentType]  # cyclonedds array
        m.q, m.dq, m.tau_est, m.mode = STATE_Q[i], STATE_DQ[i], STATE_TAU[i], 1
    state.imu_state.quaternion = list(STATE_QUAT)  # pyright: ignore[reportAttributeAccessIssue]  # cyclonedds array
    state.imu_state.gyroscope = list(STATE_GYRO)  # pyright: ignore[reportAttributeAccessIssue]  # cyclonedds array
    state.imu_state.accelerometer = list(STATE_ACC)  # pyright: ignore[reportAttributeAccessIssue]  # cyclonedds array

    stop = threading.Event()

    def control() -> None:  # stdin: pause | resume | quit
        for line in sys.stdin:
            word = line.strip()
            with lock:
                if word == "pause":
                    rec["paused"] = True
                elif word == "resume":
                    rec["paused"] = False
                elif word == "snapshot":
                    print(
                        json.dumps(
                            {k: v for k, v in rec.items() if k != "last"} | {"last": rec["last"]}
                        ),
                        flush=True,
                    )
            if word == "quit":
                break
        stop.set()

    threading.Thread(target=control, daemon=True).start()
    print(json.dumps({"ready": True}), flush=True)
    t0 = time.perf_counter()
    ticker = Ticker(1.0 / rate_hz, max_lag_s=0.5, spin_s=0.0)
    while not stop.is_set():
        with lock:
            paused = rec["paused"]
        if not paused:
            state.tick += 2
            state_writer.write(state)
            with lock:
                rec["states"] += 1
        ticker.wait(stop)
    with lock:
        rec["publish_hz"] = rec["states"] / (time.perf_counter() - t0)
        print(json.dumps(rec), flush=True)
    del readers


# ============================================================================ test helpers


class FakeRobot:
    """The fake G1 subprocess; ``snapshot()`` and ``close()`` return its record."""

    def __init__(self, domain: int, mode_machine: int, initial_mode: str = "ai"):
        self.domain, self.mode_machine = domain, mode_machine
        env = {**os.environ, "CYCLONEDDS_URI": loopback_uri(), "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "fake-robot",
                str(domain),
                str(mode_machine),
                initial_mode,
                "500",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None  # both piped
        self._stdin, self._stdout = self.proc.stdin, self.proc.stdout
        line = self._stdout.readline()
        assert line and json.loads(line).get("ready"), f"fake robot did not start: {line!r}"

    def send(self, word: str) -> None:
        self._stdin.write(word + "\n")
        self._stdin.flush()

    def snapshot(self) -> dict:
        self.send("snapshot")
        return json.loads(self._stdout.readline())

    def close(self) -> dict:
        if self.proc.poll() is not None:
            return {}
        try:
            self.send("quit")
            out = self._stdout.readline()
            self.proc.wait(timeout=10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        return json.loads(out) if out else {}


@pytest.fixture
def dds_env(monkeypatch):
    pytest.importorskip("cyclonedds", reason=f"CycloneDDS is not installed; run {INSTALL} .venv")
    monkeypatch.setenv("CYCLONEDDS_URI", loopback_uri())
    return random.randint(1, 230)


@pytest.fixture
def fake_robot(dds_env):
    robot = FakeRobot(dds_env, random.randint(1, 200))
    yield robot
    robot.close()


def command(q, kp, kd):
    from common.messages import now_ns
    from tests.samples import joint_command

    return joint_command(now_ns(), q, kp, kd)


# ============================================================================ tests


def test_bridge_against_fake_g1(fake_robot):
    """Acceptance 4: release first, LowState → RobotState, JointCommand → LowCmd with CRC."""
    from common.base_estimator import BaseEstimator
    from services.robot import make_robot
    from services.robot.unitree import UnitreeConfig, UnitreeRobot

    reference = BaseEstimator()  # built first: loading the model would stall the DDS reader
    with make_robot(UnitreeConfig(domain_id=fake_robot.domain, release_wait_s=0.05)) as robot:
        assert isinstance(robot, UnitreeRobot)
        assert robot.released_mode == "ai"
        state = robot.read_state()
        np.testing.assert_allclose(state.q, STATE_Q[:NUM_JOINTS], atol=1e-6)
        np.testing.assert_allclose(state.dq, STATE_DQ[:NUM_JOINTS], atol=1e-6)
        np.testing.assert_allclose(state.tau, STATE_TAU[:NUM_JOINTS], atol=1e-6)
        quat = np.asarray(STATE_QUAT) / np.linalg.norm(STATE_QUAT)
        np.testing.assert_allclose(state.imu_quat, quat, atol=1e-6)
        np.testing.assert_allclose(state.imu_gyro, STATE_GYRO, atol=1e-6)
        np.testing.assert_allclose(state.imu_acc, STATE_ACC, atol=1e-6)
        assert state.source == "unitree"
        # No base pose from the G1: the leg-odometry estimate, its origin where it stood.
        est = reference.update(state.q, state.imu_quat, 0.0)
        assert state.base_pos_m is not None and state.base_quat is not None
        np.testing.assert_allclose(state.base_pos_m, est.pos_m)
        np.testing.assert_array_equal(state.base_pos_m[:2], 0.0)
        np.testing.assert_array_equal(state.base_quat, state.imu_quat)

        n0, t0 = robot.stats()["lowstates"], time.monotonic()
        sent = []
        for k in range(25):  # 0.5 s at 50 Hz
            q = [0.1 * math.sin(0.2 * k + i) for i in range(NUM_JOINTS)]
            kp = [20.0 + i for i in range(NUM_JOINTS)]
            kd = [0.5 + 0.1 * i for i in range(NUM_JOINTS)]
            robot.send_command(command(q, kp, kd))
            sent.append((q, kp, kd))
            time.sleep(0.02)
        n1 = robot.stats()["lowstates"]
        rate = (n1 - n0) / (time.monotonic() - t0)
        time.sleep(0.2)
        rec = fake_robot.snapshot()

    assert rec["releases"] >= 1 and rec["checks"] >= 2
    assert rec["cmds_before_release"] == 0
    assert rec["bad"] == []
    assert rec["cmds"] >= 20, rec[
        "cmds"
    ]  # reliable writer; a few may coalesce in the fake's KeepLast(1)
    q, kp, kd = sent[-1]
    last = rec["last"]
    np.testing.assert_allclose(last["q"][:NUM_JOINTS], q, atol=1e-6)
    np.testing.assert_allclose(last["kp"][:NUM_JOINTS], kp, atol=1e-5)
    np.testing.assert_allclose(last["kd"][:NUM_JOINTS], kd, atol=1e-6)
    assert last["q"][NUM_JOINTS:] == [0.0] * (HG_MOTORS - NUM_JOINTS)
    assert last["kp"][NUM_JOINTS:] == [0.0] * (HG_MOTORS - NUM_JOINTS)
    assert n1 > n0, "no LowState taken while commands went out"  # its rate is a benchmark's
    print(f"LowState taken at {rate:.0f} Hz; fake robot published at its 500 Hz target")


def test_bridge_guard_against_fake_g1(fake_robot, bus_config):
    """Acceptance 6: the bridge's guard and e-stop with the unitree backend.

    A controller publishes at 50 Hz; a second publisher sends stale, future and foreign
    commands (kp 33 on motor 0: a value nothing else sends), refused while the
    controller's are applied; then, on the controller's identity, out-of-sequence commands
    and, with its next seq, out-of-limit, 10x-gain and 1 rad-step commands: the identity
    is contested (the standby holds) and trusted again once the spoofer is quiet. Over
    every LowCmd the fake G1 received, nothing rejected arrived and nothing exceeded the
    limits, the gain caps or the step bound; an e-stop reaches it as damping.
    """
    from common.bus import Bus
    from common.g1 import POS_LOWER, POS_UPPER
    from common.messages import Heartbeat, JointCommand, SafetyCommand, decode, encode, now_ns
    from common.topics import HEARTBEAT, JOINT_COMMAND, SAFETY
    from services.robot.guard import GuardConfig
    from services.robot.service import RobotServiceConfig, run
    from services.robot.unitree import UnitreeConfig
    from tests.samples import joint_command
    from tracking.twist2 import TWIST2_KD, TWIST2_KP

    guard = GuardConfig()
    q0 = np.array(STATE_Q[:NUM_JOINTS])
    cfg = RobotServiceConfig(
        robot=UnitreeConfig(domain_id=fake_robot.domain, release_wait_s=0.05), bus=bus_config
    )
    stop = threading.Event()
    out: dict = {}
    bridge = threading.Thread(target=lambda: out.setdefault("robot", run(cfg, stop)))
    beats: list = []
    bridge.start()
    try:
        with Bus(bus_config, "controller") as ctrl, Bus(bus_config, "rogue") as rogue_bus:
            rogue_bus.session.declare_subscriber(
                rogue_bus.key(HEARTBEAT, service="robot"),
                lambda s: beats.append(decode(s.payload.to_bytes(), Heartbeat)),
            )
            pub = ctrl.publisher(JOINT_COMMAND)
            rogue = rogue_bus.session.declare_publisher(
                rogue_bus.key(JOINT_COMMAND), **JOINT_COMMAND.qos.publisher_kwargs()
            )
            safety = rogue_bus.publisher(SAFETY)

            def legit() -> None:
                pub.put(JointCommand(stamp_ns=now_ns(), q_des=q0, kp=TWIST2_KP, kd=TWIST2_KD))
                time.sleep(0.02)

            def spoof(stamp_ns, seq, source="controller", q=q0, kp=None, kd=TWIST2_KD) -> None:
                if kp is None:
                    kp = np.r_[33.0, TWIST2_KP[1:]]
                rogue.put(encode(joint_command(stamp_ns, q, kp, kd, seq=seq, source=source)))

            up, down = q0 + 1.0 < POS_UPPER, q0 - 1.0 > POS_LOWER
            q_step = np.where(up, q0 + 1.0, np.where(down, q0 - 1.0, q0))
            deadline = time.monotonic() + 20
            while (
                not beats and time.monotonic() < deadline
            ):  # the bridge is up (DDS connect, release)
                legit()
            n = 5
            for _ in range(
                n
            ):  # other senders: refused, the controller's commands applied throughout
                for bad in (
                    lambda: spoof(now_ns() - int(1e9), pub.seq + 1),  # stale
                    lambda: spoof(now_ns() + int(3600e9), pub.seq + 1),  # future
                    lambda: spoof(now_ns(), pub.seq + 1, source="replay"),
                ):  # foreign
                    bad()
                    legit()
                    legit()

            def beat_once(pred) -> Heartbeat:
                """Keep driving (a quiet stream would be a restart) until a heartbeat sent after
                this call satisfies ``pred`` (its counters caught up with what was sent; on a
                loaded host the last spoofs may be counted a beat late), or 5 s passed."""
                n_beats, t_end = len(beats), time.monotonic() + 5
                while time.monotonic() < t_end and (len(beats) == n_beats or not pred(beats[-1])):
                    legit()
                return beats[-1]

            refused = beat_once(
                lambda b: (
                    b.errors.get("guard_future", 0) >= n and b.errors.get("guard_foreign", 0) >= n
                )
            )
            for _ in range(n):  # a second sender on the controller's identity: contested
                for bad in (
                    lambda: spoof(now_ns(), pub.seq - 3),  # sequence
                    lambda: spoof(now_ns(), pub.seq + 1, q=POS_UPPER + 1.0, kp=TWIST2_KP),  # limit
                    lambda: spoof(
                        now_ns(), pub.seq + 1, kp=10 * TWIST2_KP, kd=10 * TWIST2_KD
                    ),  # gains
                    lambda: spoof(now_ns(), pub.seq + 1, q=q_step, kp=TWIST2_KP),
                ):  # 1 rad step
                    bad()
                    legit()
                    legit()
            contested = beat_once(lambda b: b.errors.get("guard_contested", 0) >= n)
            deadline = (
                time.monotonic() + guard.contest_s + 0.6
            )  # the spoofer went quiet: trusted again
            while time.monotonic() < deadline:
                legit()
            guarded = beat_once(
                lambda b: b.info["command_source"] == "controller" and not b.info["standby"]
            )
            rec = fake_robot.snapshot()
            safety.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
            for _ in range(10):
                legit()  # refused while latched
            estopped = fake_robot.snapshot()
            time.sleep(0.6)
            latched = beats[-1]
            safety.put(SafetyCommand(stamp_ns=now_ns(), action="rearm", reason="test"))
            deadline = (
                time.monotonic() + 3
            )  # a LowState gap on a loaded host can refuse a few (StaleError)
            while time.monotonic() < deadline:
                legit()
                rearmed = fake_robot.snapshot()
                if rearmed["last"]["kp"][0] > 0:
                    break
    finally:
        stop.set()
        bridge.join(20)

    err = refused.errors
    assert err.get("guard_future") == n and err.get("guard_foreign") == n
    assert (
        err.get("guard_stale", 0) >= n
    )  # plus controller commands delayed > max_age_s on a loaded host
    assert (
        "guard_sequence" not in err
        and "guard_contested" not in err
        and refused.info["guard_clamped"] == 0
    )
    err = contested.errors
    assert err.get("guard_sequence", 0) >= 1 and err.get("guard_contested", 0) >= n
    assert contested.info["command_timeouts"] >= 1  # the standby held the robot meanwhile
    assert guarded.info["command_source"] == "controller" and not guarded.info["standby"]
    assert rec["bad"] == [] and rec["cmds"] > 50
    assert 33.0 not in rec["kp0"]  # no rejected command reached the robot
    m = slice(0, NUM_JOINTS)
    assert np.all(np.array(rec["kp_max"][m]) <= np.array(guard.kp_max) + 1e-3)
    assert np.all(np.array(rec["kd_max"][m]) <= np.array(guard.kd_max) + 1e-4)
    assert np.all(np.array(rec["q_max"][m]) <= POS_UPPER + 1e-5) and np.all(
        np.array(rec["q_min"][m]) >= POS_LOWER - 1e-5
    )
    assert max(rec["step_max"][m]) <= guard.max_step_rad + 1e-5
    # E-stop: damping at once (kp 0, kd = damping_kd, q = measured), commands refused until rearm.
    last = estopped["last"]
    assert last["kp"][m] == [0.0] * NUM_JOINTS
    np.testing.assert_allclose(last["kd"][m], guard.damping_kd, atol=1e-6)
    np.testing.assert_allclose(last["q"][m], q0, atol=1e-6)
    assert (
        latched.info["estop"]
        and latched.info["damping"]
        and latched.errors.get("guard_estop", 0) >= 5
    )
    np.testing.assert_allclose(rearmed["last"]["kp"][m], TWIST2_KP, atol=1e-4)
    assert out["robot"]["estop"] is False and out["robot"]["estops"] == 1


def test_stale_lowstate_raises_and_sends_nothing(fake_robot):
    from common.errors import StaleError
    from services.robot import make_robot
    from services.robot.unitree import UnitreeConfig

    zeros = [0.0] * NUM_JOINTS
    with make_robot(
        UnitreeConfig(domain_id=fake_robot.domain, release_wait_s=0.05, max_state_age_s=0.05)
    ) as robot:
        robot.send_command(command(zeros, zeros, zeros))
        time.sleep(0.1)
        before = fake_robot.snapshot()["cmds"]
        fake_robot.send("pause")
        time.sleep(0.3)
        with pytest.raises(StaleError, match="LowState is stale"):
            robot.read_state()
        with pytest.raises(StaleError):
            robot.send_command(command(zeros, zeros, zeros))
        time.sleep(0.1)
        assert fake_robot.snapshot()["cmds"] == before
        fake_robot.send("resume")
        time.sleep(0.2)
        robot.read_state()
        robot.send_command(command(zeros, zeros, zeros))


def test_bad_command_never_reaches_the_robot(fake_robot):
    from common.errors import NonFiniteError, ShapeError
    from common.messages import JointCommand, now_ns
    from services.robot import make_robot
    from services.robot.unitree import UnitreeConfig

    with make_robot(UnitreeConfig(domain_id=fake_robot.domain, release_wait_s=0.05)) as robot:
        bad = JointCommand.__new__(JointCommand)  # bypass the message's own validation
        for name, value in (
            ("stamp_ns", now_ns()),
            ("q_des", np.full(NUM_JOINTS, np.nan)),
            ("kp", np.zeros(NUM_JOINTS)),
            ("kd", np.zeros(NUM_JOINTS)),
        ):
            object.__setattr__(bad, name, value)
        with pytest.raises(NonFiniteError):
            robot.send_command(bad)
        object.__setattr__(bad, "q_des", np.zeros(12))
        with pytest.raises(ShapeError):
            robot.send_command(bad)
        time.sleep(0.2)
    assert fake_robot.snapshot()["cmds"] == 0


def test_no_robot_is_a_clear_error(dds_env):
    from services.robot import make_robot
    from services.robot.unitree import UnitreeConfig, UnitreeLinkError

    robot = make_robot(UnitreeConfig(domain_id=dds_env, rpc_timeout_s=0.5))
    with pytest.raises(UnitreeLinkError, match="MotionSwitcher"):
        robot.connect()
    assert not robot.is_connected
    robot = make_robot(
        UnitreeConfig(domain_id=dds_env, release_motion_service=False, connect_timeout_s=0.3)
    )
    with pytest.raises(UnitreeLinkError, match="no LowState"):
        robot.connect()


def test_lowcmd_wire_layout_and_crc():
    """Our LowCmd_ serializes to the SDK's field layout; the CRC equals the SDK's algorithm."""
    pytest.importorskip("cyclonedds", reason=f"CycloneDDS is not installed; run {INSTALL} .venv")
    from services.robot import unitree_idl as idl

    assert idl.LowCmd_.__idl__.idl_transformed_typename == "unitree_hg::msg::dds_::LowCmd_"
    assert idl.LowState_.__idl__.idl_transformed_typename == "unitree_hg::msg::dds_::LowState_"
    assert hex(idl.crc32_mpeg2(b"123456789")) == "0x376e6e7"  # the CRC-32/MPEG-2 check value

    rng = random.Random(0)
    cmd = idl.default_lowcmd()
    cmd.mode_pr, cmd.mode_machine = 1, rng.randint(0, 255)
    for m in cmd.motor_cmd:  # pyright: ignore[reportGeneralTypeIssues]  # cyclonedds array
        m.mode, m.reserve = rng.randint(0, 255), rng.randint(0, 2**32 - 1)
        m.q, m.dq, m.tau, m.kp, m.kd = (
            struct.unpack("<f", struct.pack("<f", rng.uniform(-5, 5)))[0] for _ in range(5)
        )
    cmd.reserve = [rng.randint(0, 2**32 - 1) for _ in range(4)]  # pyright: ignore[reportAttributeAccessIssue]  # cyclonedds array
    cmd.crc = 0xDEADBEEF  # the crc field itself does not enter the CRC
    assert idl.lowcmd_crc(cmd) == sdk_lowcmd_crc(cmd)

    # XCDR1 little-endian, final struct: uint8, uint8, then MotorCmd_{uint8, float32 x5, uint32} x35
    # (natural alignment from the start of the payload), uint32[4], uint32.
    fmt = "<2B" + "Bx5fI" + "B3x5fI" * 34 + "5I"
    values = [cmd.mode_pr, cmd.mode_machine]
    for m in cmd.motor_cmd:  # pyright: ignore[reportGeneralTypeIssues]  # cyclonedds array
        values += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, m.reserve]
    values += list(cmd.reserve) + [cmd.crc]  # pyright: ignore[reportArgumentType]  # cyclonedds array
    wire = cmd.serialize()
    assert wire[:2] == b"\x00\x01"  # CDR little-endian encapsulation
    assert wire[4:] == struct.pack(fmt, *values)
    assert idl.LowCmd_.deserialize(wire) == cmd


def test_missing_cyclonedds_names_the_install_script():
    code = (
        "import sys; sys.modules['cyclonedds'] = None\n"
        "from services.robot import make_robot, available_robots\n"
        "from services.robot.unitree import UnitreeConfig\n"
        "assert 'unitree' in available_robots()\n"
        "try:\n    make_robot(UnitreeConfig())\nexcept ImportError as e:\n    print(e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert INSTALL in out.stdout


if __name__ == "__main__" and sys.argv[1:2] == ["fake-robot"]:
    sys.path.insert(0, str(REPO))
    fake_robot_main(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], float(sys.argv[5]))
