"""Gripper servo drivers against an emulated servo on a pty, the real SDKs on the client side
(dynamixel-sdk for Protocol 2.0, feetech-servo-sdk for STS/SCS): calibration, widths, goal
widths, and the failures (missing port, silent servo, out-of-range reading, unplugged
adapter) that must give typed errors and ``valid=False``, never a width."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.harness import run_module
from common.bus import Bus
from common.errors import ConfigError, DeviceError, NonFiniteError, ShapeError
from common.gripper_driver import (
    CalibrateConfig,
    GripperCalibration,
    GripperFaultError,
    GripperPoller,
    GripperPortError,
    GripperRangeError,
    ServoGripper,
    calibrate,
    make_grippers,
)
from common.messages import GripperState, decode
from common.topics import GRIPPER
from services.capture.gripper import GripperConfig, GripperSource
from services.recorder.background import RecorderThread
from services.recorder.control import recorder_command
from services.recorder.reader import read_recording
from services.recorder.service import RecorderConfig
from tests.servo_emulator import ServoEmulator

pytest.importorskip("dynamixel_sdk", reason="the grippers extra: pip install -e '.[grippers]'")
pytest.importorskip("scservo_sdk", reason="the grippers extra: pip install -e '.[grippers]'")

ROOT = Path(__file__).resolve().parents[1]
KINDS = ["dynamixel", "sts", "scs"]
BAUD = {"dynamixel": 57600, "sts": 1_000_000, "scs": 1_000_000}
PITCH_M_PER_REV = 0.0314  # a 10 mm pitch-diameter pinion: π × 10 mm per revolution
CLOSED, OPEN = 1000, 2600  # ticks
# The SDKs wait 2 × latency timer + 2 ms for a reply: 34 ms at the adapters' default 16 ms,
# which a test on a loaded machine can miss; 100 ms gives the emulator 202 ms.
LATENCY_TIMER_MS = 100


def per_tick(racks=2, ticks_per_rev=4096):
    return racks * PITCH_M_PER_REV / ticks_per_rev


@pytest.fixture(params=KINDS)
def servo(request):
    em = ServoEmulator(request.param, servo_id=7, model=1060 + KINDS.index(request.param))
    yield em
    em.close()


def calibrated(servo: ServoEmulator, path: Path) -> GripperCalibration:
    """Calibrate over the real SDK: the 'hand' closes and opens the emulated jaws."""
    prompts = []

    def hand(text: str) -> None:
        prompts.append(text)
        servo.set_position(CLOSED if len(prompts) == 1 else OPEN)

    cfg = CalibrateConfig(
        servo.kind,
        servo.path,
        path,
        PITCH_M_PER_REV,
        servo_id=7,
        baud=BAUD[servo.kind],
        racks=2,
        latency_timer_ms=LATENCY_TIMER_MS,
    )
    calib = calibrate(cfg, wait=hand)
    assert [p.split(",")[0] for p in prompts] == ["close the jaws fully", "open the jaws fully"]
    calib.save(path)
    return calib


def test_width_map_by_hand():
    c = GripperCalibration("sts", "/dev/null", 1_000_000, 1, 777, CLOSED, OPEN, PITCH_M_PER_REV)
    # 2 racks × 0.0314 m/rev × 1600 ticks / 4096 ticks/rev = 24.53125 mm
    assert c.open_width_m == pytest.approx(2 * 0.0314 * 1600 / 4096)
    assert c.width_m(1800) == pytest.approx(2 * 0.0314 * 800 / 4096)
    assert c.width_m(CLOSED - 5) == 0.0 and c.width_m(OPEN + 5) == c.open_width_m  # tolerance
    assert c.ticks(c.width_m(2222)) == 2222
    assert c.ticks(1.0) == OPEN and c.ticks(-1.0) == CLOSED  # goals clip to the stroke
    for bad in (CLOSED - 9, OPEN + 9, 0, -1000):
        with pytest.raises(GripperRangeError, match="outside its calibrated stroke"):
            c.width_m(bad)
    # Jaws that open towards smaller positions, one rack, a 5 mm closed opening.
    r = GripperCalibration(
        "dynamixel", "/dev/null", 57600, 1, 1060, 3000, 1000, 0.02, racks=1, closed_width_m=0.005
    )
    assert r.open_width_m == pytest.approx(0.005 + 0.02 * 2000 / 4096)
    assert r.width_m(2500) == pytest.approx(0.005 + 0.02 * 500 / 4096)
    assert r.ticks(0.005 + 0.02 * 500 / 4096) == 2500
    with pytest.raises(ConfigError, match="did the jaws move"):
        GripperCalibration("sts", "/dev/null", 1_000_000, 1, 777, 1000, 1010, 0.02)


def test_calibrate_read_and_goal_widths(servo, tmp_path):
    calib = calibrated(servo, tmp_path / "left.json")
    assert (calib.closed_ticks, calib.open_ticks) == (CLOSED, OPEN)
    assert calib.model_number == servo.model and not servo.torque  # hand-moved: torque off
    assert GripperCalibration.load(tmp_path / "left.json") == calib

    (driver,) = make_grippers([str(tmp_path / "left.json")])
    assert isinstance(driver, ServoGripper)
    driver.open()
    try:
        for ticks in (CLOSED, 1333, 2048, OPEN):
            servo.set_position(ticks)
            assert driver.width_m() == pytest.approx((ticks - CLOSED) * per_tick())
        for width in (0.0, 0.01, 0.02):
            driver.set_goal_m(width)
            want = CLOSED + round(width / per_tick())
            assert servo.torque and servo.goal == want  # torque on for goals
            assert driver.width_m() == pytest.approx((want - CLOSED) * per_tick())
        driver.set_goal_m(0.5)  # beyond the stroke: clipped to fully open
        assert servo.goal == OPEN
    finally:
        driver.close()
    assert not servo.torque  # closing releases what the goals enabled


def test_wrong_model_on_the_port_is_a_fault(servo, tmp_path):
    calib = calibrated(servo, tmp_path / "left.json")
    other = GripperCalibration(**{**calib.__dict__, "model_number": calib.model_number + 1})
    other.save(tmp_path / "other.json")
    (driver,) = make_grippers([str(tmp_path / "other.json")])
    with pytest.raises(GripperFaultError, match="another servo"):
        driver.open()


def test_missing_port_is_a_typed_error(tmp_path):
    calib = GripperCalibration("dynamixel", "/dev/ttyUSB_gone", 57600, 1, 1060, CLOSED, OPEN, 0.03)
    calib.save(tmp_path / "left.json")
    (driver,) = make_grippers([str(tmp_path / "left.json")])
    with pytest.raises(GripperPortError, match="cannot open gripper port /dev/ttyUSB_gone"):
        driver.open()
    src = GripperSource(GripperConfig(left=str(tmp_path / "left.json"), right="sim"))
    with pytest.raises(DeviceError, match="/dev/ttyUSB_gone"):
        src.connect()
    with pytest.raises(ConfigError, match="calibration .* does not exist"):
        make_grippers([str(tmp_path / "nope.json")])


def test_no_driver_named_is_a_config_error():
    """The default config invents nothing: the simulated gripper runs only by name."""
    with pytest.raises(ConfigError, match="no gripper driver named"):
        GripperSource(GripperConfig()).connect()


def test_failures_make_the_side_invalid_never_a_width(tmp_path):
    """A silent servo, a reading outside the stroke and an unplugged adapter each give their
    typed error, counted, and that side reads valid=False with width 0; the other side and a
    recovered servo read on."""
    left = ServoEmulator("dynamixel", servo_id=7, model=1060)
    right = ServoEmulator("sts", servo_id=7, model=1061)
    try:
        files = []
        for em, name in ((left, "l"), (right, "r")):
            calibrated(em, tmp_path / f"{name}.json")
            files.append(str(tmp_path / f"{name}.json"))
        poller = GripperPoller(make_grippers(files), max_age_s=10.0)
        for d in poller.drivers:
            d.open()
        left.set_position(1800)
        right.set_position(2000)

        def step():
            poller.poll_once()
            return poller.latest(time.time_ns())

        r = step()
        assert r.valid.tolist() == [True, True]
        np.testing.assert_allclose(r.width_m, [800 * per_tick(), 1000 * per_tick()])
        left.set_silent(True)
        r = step()
        assert r.valid.tolist() == [False, True] and r.width_m[0] == 0.0
        assert poller.errors["GripperSilentError"] == 1 and "no status" in poller.last_error
        left.set_silent(False)
        assert step().valid.tolist() == [True, True]
        left.set_position(OPEN + 400)  # the pinion slipped
        r = step()
        assert r.valid.tolist() == [False, True] and poller.errors["GripperRangeError"] == 1
        left.set_position(1800)
        right.unplug()
        r = step()
        assert r.valid.tolist() == [True, False] and r.width_m[1] == 0.0
        assert poller.errors["GripperPortError"] == 1
        # Stale: a side not read for longer than max_age_s is not valid either.
        assert not poller.latest(time.time_ns() + 11 * 10**9).valid.any()
        with pytest.raises(ShapeError):
            poller.set_goals(np.zeros(3))
        with pytest.raises(NonFiniteError):
            poller.set_goals(np.array([np.nan, 0.01]))
        poller.stop()
    finally:
        left.close()
        right.close()


def wait_for(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_gripper_source_publishes_measured_widths_and_nothing_valid_from_a_silent_servo(
    tmp_path,
):
    left = ServoEmulator("dynamixel", servo_id=7, model=1060)
    right = ServoEmulator("sts", servo_id=7, model=1061)
    try:
        for em, name in ((left, "l"), (right, "r")):
            calibrated(em, tmp_path / f"{name}.json")
        left.poke(64, 1)  # torque left on by an earlier user: the source releases it
        left.set_position(1500)
        right.set_position(2100)
        cfg = GripperConfig(
            left=str(tmp_path / "l.json"),
            right=str(tmp_path / "r.json"),
            max_age_s=2.0,  # a loaded test machine may starve the gripper thread
        )
        src = GripperSource(cfg)
        src.connect()
        msgs: list[GripperState] = []

        def published(valid: list[bool] | None) -> bool:
            out = src.poll(time.time_ns())
            for em in out:
                assert em.topic is GRIPPER and isinstance(em.msg, GripperState)
                msgs.append(em.msg)
            return (not out) if valid is None else bool(out and msgs[-1].valid.tolist() == valid)

        try:
            assert not left.torque
            assert wait_for(lambda: published([True, True])) and src.state == "running"
            np.testing.assert_allclose(msgs[-1].width_m, [500 * per_tick(), 1100 * per_tick()])
            left.set_silent(True)
            assert wait_for(lambda: published([False, True]))
            assert msgs[-1].width_m[0] == 0.0 and src.state == "no device"
            assert src.errors["GripperSilentError"] > 0
            right.set_silent(True)
            assert wait_for(lambda: published(None))  # neither valid: no message at all
            n = len(msgs)
            for _ in range(20):
                assert published(None)
            assert len(msgs) == n
            # Every message while the left servo was silent marked it invalid, width 0.
            first_bad = next(i for i, m in enumerate(msgs) if not m.valid[0])
            assert all(not m.valid[0] and m.width_m[0] == 0.0 for m in msgs[first_bad:])
        finally:
            src.disconnect()
    finally:
        left.close()
        right.close()


def test_calibrate_command_line(tmp_path):
    """``python -m common.gripper_driver calibrate`` prompts, measures and writes the file."""
    help_ = run_module("common.gripper_driver", "calibrate", "--help", timeout_s=60)
    assert help_.returncode == 0 and "--pitch-m-per-rev" in help_.stdout
    servo = ServoEmulator("sts", servo_id=3, model=777)
    out = tmp_path / "right.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "common.gripper_driver",
            "calibrate",
            "--kind",
            "sts",
            "--port",
            servo.path,
            "--servo-id",
            "3",
            "--baud",
            "1000000",
            "--pitch-m-per-rev",
            str(PITCH_M_PER_REV),
            "--latency-timer-ms",
            str(LATENCY_TIMER_MS),
            "--output",
            str(out),
        ],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdin is not None and proc.stdout is not None
    try:
        seen = b""
        for word, ticks in ((b"close the jaws", CLOSED), (b"open the jaws", OPEN)):
            while word not in seen:
                ready, _, _ = select.select([proc.stdout], [], [], 30)
                assert ready, f"no prompt {word!r}; got {seen!r}"
                chunk = os.read(proc.stdout.fileno(), 4096)
                assert chunk, f"calibrate exited: {seen!r} {proc.stderr.read()!r}"  # type: ignore[union-attr]
                seen += chunk
            servo.set_position(ticks)
            proc.stdin.write(b"\n")
            proc.stdin.flush()
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        servo.close()
    calib = GripperCalibration.load(out)
    assert (calib.kind, calib.servo_id, calib.model_number) == ("sts", 3, 777)
    assert (calib.closed_ticks, calib.open_ticks) == (CLOSED, OPEN)


def test_a_silent_servo_is_recorded_invalid_never_as_a_width(bus_config, tmp_path):
    """Capture → bus → recorder → mcap: once the left servo falls silent, no message in the
    file marks it valid, and every valid width in the file is the measured one."""
    left = ServoEmulator("dynamixel", servo_id=7, model=1060)
    right = ServoEmulator("sts", servo_id=7, model=1061)
    try:
        for em, name in ((left, "l"), (right, "r")):
            calibrated(em, tmp_path / f"{name}.json")
        left.set_position(1500)
        right.set_position(2100)
        src = GripperSource(
            GripperConfig(
                left=str(tmp_path / "l.json"), right=str(tmp_path / "r.json"), max_age_s=2.0
            )
        )
        cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path), autostart=True, task="grip")
        with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
            pub = bus.publisher(GRIPPER)
            src.connect()
            sent, silenced = 0, False
            deadline = time.monotonic() + 30
            try:
                while time.monotonic() < deadline:
                    for em in src.poll(time.time_ns()):
                        assert isinstance(em.msg, GripperState)
                        pub.put(em.msg)
                        sent += 1
                        if not silenced and em.msg.valid.all() and sent >= 5:
                            left.set_silent(True)
                            silenced = True
                        elif silenced and not em.msg.valid[0]:
                            silenced = "seen"
                    if silenced == "seen" and sent >= 30:
                        break
                    time.sleep(0.01)
            finally:
                src.disconnect()
            assert silenced == "seen", f"{sent} messages, left never invalid"
            assert wait_for(lambda: rt.recorder.written >= sent)
            stop = recorder_command(bus.session, "test", "stop")
        (path,) = stop["files"]
        got = [decode(m.data) for m in read_recording(path).by_topic(pub.key)]
        assert len(got) == sent
        grips = [m for m in got if isinstance(m, GripperState)]
        first_bad = next(i for i, m in enumerate(grips) if not m.valid[0])
        assert first_bad >= 1 and not any(m.valid[0] for m in grips[first_bad:])
        assert all(m.width_m[0] == 0.0 for m in grips[first_bad:])
        for m in grips:  # a valid width is always what the servo measured
            assert not m.valid[0] or m.width_m[0] == pytest.approx(500 * per_tick())
            assert not m.valid[1] or m.width_m[1] == pytest.approx(1100 * per_tick())
        assert grips[-1].valid[1]  # the right servo read on
    finally:
        left.close()
        right.close()
