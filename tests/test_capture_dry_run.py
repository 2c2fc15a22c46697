"""``python -m services.capture source:rig --dry-run``: every device the real rig would open
is listed with what opening it gave, and the run fails while any is missing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.servo_emulator import ServoEmulator
from tests.test_gripper_driver import calibrated

pytest.importorskip("dynamixel_sdk", reason="the grippers extra: pip install -e '.[grippers]'")
pytest.importorskip("xrobotoolkit_sdk", reason="the pico extra: pip install -e '.[pico]'")

ROOT = Path(__file__).resolve().parents[1]


def dry_run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.capture", "source:rig", *args, "--dry-run"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_dry_run_lists_each_device_and_fails_for_each_missing_one(tmp_path):
    servo = ServoEmulator("dynamixel", servo_id=7, model=1060)
    try:
        calibrated(servo, tmp_path / "left.json")
        proc = dry_run(
            "--source.pico.require-data-s",
            "0.2",
            "--source.gripper.left",
            str(tmp_path / "left.json"),
            "--source.gripper.right",
            str(tmp_path / "right.json"),
            "--source.camera.left",
            str(tmp_path / "left.mp4"),
            "--source.camera.right",
            "",
        )
    finally:
        servo.close()
    assert proc.returncode == 1, proc.stderr
    lines = [ln.strip() for ln in proc.stdout.splitlines() if ": " in ln]
    want = [
        ("pico: the XRoboToolkit PC service", "MISSING: NoDeviceError: no data"),
        (f"left gripper: dynamixel servo 7 on {servo.path} at 57600 baud", ": ok"),
        ("right gripper", "MISSING: ConfigError: gripper calibration"),
        ("camera", "MISSING: DeviceError: left camera"),
    ]
    for head, tail in want:
        assert any(head in ln and tail in ln for ln in lines), (head, tail, proc.stdout)
    assert "terminate called" not in proc.stderr


def test_dry_run_of_a_rig_that_names_no_gripper_says_so():
    proc = dry_run("--source.pico.require-data-s", "0.2", "--source.camera.left", "")
    assert proc.returncode == 1
    assert "left gripper '': MISSING: ConfigError: no gripper driver named" in proc.stdout
