"""The PICO source with the real XRoboToolkit binding (the ``pico`` extra) and no PC service:
"no device", never keypoints, and a clean exit in every path (the SDK aborts a process that
exits with it open). Each case runs in its own interpreter: the SDK is process-global."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from services.capture.pico_convert import (
    PicoCalibration,
    PicoSample,
    keypoints_from_sample,
    pose_to_world,
)

pytest.importorskip("xrobotoolkit_sdk", reason="the pico extra: pip install -e '.[pico]'")

ROOT = Path(__file__).resolve().parents[1]
ABORT = "terminate called"


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_the_binding_defines_the_calls_the_source_uses():
    import xrobotoolkit_sdk as xrt

    for name in (
        "init",
        "close",
        "get_left_controller_pose",
        "get_right_controller_pose",
        "is_body_data_available",
        "get_body_joints_pose",
        "get_time_stamp_ns",
    ):
        assert callable(getattr(xrt, name)), name
    assert "x,y,z,qx,qy,qz,qw" in (xrt.get_body_joints_pose.__doc__ or "")


def test_no_service_is_no_device_and_the_process_exits_clean():
    proc = run_python(
        """
        from services.capture.pico import PicoConfig, PicoSource
        from services.capture.source import NoDeviceError
        src = PicoSource(PicoConfig(require_data_s=0.3))
        try:
            src.connect()
        except NoDeviceError as err:
            print("NoDeviceError:", err)
        assert src.state == "disconnected"  # closed again
        """
    )
    assert proc.returncode == 0, proc.stderr
    assert "NoDeviceError: no data from the XRoboToolkit PC service" in proc.stdout
    assert ABORT not in proc.stderr


def test_polling_without_a_service_yields_no_keypoints_and_exit_closes_the_sdk():
    """``require_data_s=None``: connect returns; every poll is "no device", no emission; the
    process exits without disconnect() and still cleanly (the atexit close)."""
    proc = run_python(
        """
        import time
        from services.capture.pico import PicoConfig, PicoSource
        src = PicoSource(PicoConfig(require_data_s=None))
        src.connect()
        s = src.read_sample()
        print("sample", s.left_controller.shape, s.right_controller.shape, s.body, s.timestamp_ns)
        out = [src.poll(time.time_ns()) for _ in range(20)]
        print("emitted", sum(map(len, out)), src.state, src.errors)
        """
    )
    assert proc.returncode == 0, proc.stderr
    assert "sample (7,) (7,) None 0" in proc.stdout  # zeros and no body: what no service gives
    assert "emitted 0 no device {'NoDeviceError': 20}" in proc.stdout
    assert ABORT not in proc.stderr


def test_the_sdk_open_at_exit_aborts_the_process():
    """What the atexit close prevents: the binding itself, left open, aborts at exit."""
    proc = run_python("import xrobotoolkit_sdk as xrt; xrt.init()")
    assert proc.returncode != 0 and ABORT in proc.stderr


def test_sdk_layout_to_world_by_hand():
    """The SDK's convention (X right, Y up, Z back; x y z qx qy qz qw) on a whole sample:
    a left controller 0.4 m ahead (z = −0.4), 0.2 m left (x = −0.2), 1.1 m up, yawed 90°
    left (about +Y_h); TCP 0.1 m forward along the gripper: in the world it lies 0.1 m
    further left (+y), since the gripper points left."""
    s = np.sqrt(0.5)
    pose = [-0.2, 1.1, -0.4, 0.0, s, 0.0, s]
    pos, quat = pose_to_world(np.array(pose))
    np.testing.assert_allclose(pos, [0.4, 0.2, 1.1])
    np.testing.assert_allclose(quat, [s, 0, 0, s], atol=1e-12)  # +90° about world z
    body = np.zeros((24, 7))
    body[:, 6] = 1.0
    body[0, :3] = (0.0, 0.9, 0.1)  # pelvis 0.1 m behind the start, 0.9 m up
    sample = PicoSample(np.array(pose), np.array([0.2, 1.1, -0.4, 0, 0, 0, 1.0]), body, 1)
    kp, _ = keypoints_from_sample(sample, 5, PicoCalibration(tcp_offset_m=(0.1, 0.0, 0.0)))
    np.testing.assert_allclose(kp[0], [-0.1, 0.0, 0.9])  # pelvis
    np.testing.assert_allclose(kp[3], [0.4, 0.3, 1.1])  # left TCP
    np.testing.assert_allclose(kp[4], [0.5, -0.2, 1.1])  # right TCP, unrotated
