"""Capture sources and the capture service on real Zenoh sessions, real files and a real pty."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zenoh

from benchmarks.harness import service_on_bus
from common.bus import Bus
from common.errors import ConfigError, DeviceError
from common.g1 import Keypoint
from common.geometry import mat_from_quat
from common.messages import decode
from common.topics import KEYPOINTS, LOWER_BODY, REFERENCE, WRIST_CAMERA
from services.capture.camera import CameraConfig, CameraSource
from services.capture.demonstrator import FOOT_HEIGHT_M, Demonstrator
from services.capture.gripper import GripperConfig
from services.capture.service import CaptureConfig, run
from services.capture.sim import SimConfig
from services.capture.source import available_sources, make_source
from services.recorder.background import RecorderThread
from services.recorder.reader import read_recording
from services.recorder.service import RecorderConfig


def test_registry_lists_sources_and_rejects_unknown():
    assert set(available_sources()) >= {"sim", "camera", "gripper", "pico"}
    with pytest.raises(ConfigError, match=r"available sources: camera \(CameraConfig\), gripper"):
        make_source(CaptureConfig())
    assert make_source(GripperConfig()).name == "gripper"


@pytest.mark.parametrize("k", [5, 7])
def test_demonstrator_is_human_sized_and_smooth(k):
    demo = Demonstrator(k)
    ts = np.arange(0.0, demo.period_s, 1 / 90)
    poses = [demo.pose_at(t) for t in ts]
    pos = np.array([p.pos_m for p in poses])
    names = [kp for kp in demo.layout]
    pelvis, lf, rf = pos[:, 0], pos[:, 1], pos[:, 2]
    assert np.isclose(pelvis[0, 2], 0.95) and 0.55 < pelvis[:, 2].min() < 0.7  # stands, crouches
    for foot in (lf, rf):
        assert np.isclose(foot[:, 2].min(), FOOT_HEIGHT_M) and foot[:, 2].max() < 0.15
    # Each foot is on the floor whenever the other swings (steps, never hops).
    assert np.all(np.minimum(lf[:, 2], rf[:, 2]) < FOOT_HEIGHT_M + 1e-6)
    speeds = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * 90
    assert speeds.max() < 1.5  # m/s: no jumps
    assert np.abs(pos[0] - demo.pose_at(demo.period_s - 1e-9).pos_m).max() < 1e-6  # loops
    yaw = [
        np.arctan2(mat_from_quat(p.quat[0])[1, 0], mat_from_quat(p.quat[0])[0, 0]) for p in poses
    ]
    assert max(yaw) > np.pi / 2 - 0.05  # turns 90°
    grips = np.array([p.grip_m for p in poses])
    assert grips.min() < 0.02 and grips.max() > 0.07  # opens and closes both
    for side in ("left", "right"):
        tcp = pos[:, names.index(Keypoint(f"{side}_tcp"))]
        assert tcp[:, 2].min() < 0.6 and tcp[:, 2].max() > 1.0  # reaches low and high
    phases = {p.phase for p in poses}
    assert {"reach_left", "reach_right", "step_back", "turn_left", "crouch", "bend"} <= phases
    for p in poses[::50]:
        assert np.allclose(np.linalg.norm(p.quat, axis=-1), 1.0)
    if k == 7:
        knee = pos[:, 5]
        assert np.all((knee[:, 2] > 0.2) & (knee[:, 2] < pelvis[:, 2]))


def test_camera_from_a_video_file(tmp_path):
    import cv2

    path = str(tmp_path / "wrist.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter.fourcc(*"MJPG"), 30, (320, 240))
    for i in range(10):
        frame = np.full((240, 320, 3), i * 20, np.uint8)
        writer.write(frame)
    writer.release()
    src = CameraSource(CameraConfig(left=path, right="", latency_s=0.05, file_fps=100))
    with src:
        deadline = time.monotonic() + 5
        frames = []
        while len(frames) < 5 and time.monotonic() < deadline:
            frames += src.poll(time.time_ns())
            time.sleep(0.01)
    assert len(frames) >= 5
    img = cv2.imdecode(np.frombuffer(frames[0].msg.data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    assert img.shape == (224, 224, 3) and frames[0].fields == {"side": "left"}
    assert frames[0].msg.stamp_ns < time.time_ns() - 50_000_000  # latency subtracted
    with pytest.raises(DeviceError, match="cannot be opened"):
        CameraSource(CameraConfig(left=str(tmp_path / "missing.avi"), right="")).connect()


def collect(session: zenoh.Session, key: str, out: list) -> zenoh.Subscriber:
    return session.declare_subscriber(
        key, lambda s: out.append((str(s.key_expr), s.payload.to_bytes()))
    )


def test_capture_sim_and_retarget_into_recorder(bus_config, router_endpoint, tmp_path):
    """Acceptance 1, short: every published message is in the file, in order, byte-identical, no seq
    gaps.

    ``BIFROST_ACCEPTANCE_S=60`` runs the full-length version.
    """
    duration = float(os.environ.get("BIFROST_ACCEPTANCE_S", "5"))
    seen: list[tuple[str, bytes]] = []
    with Bus(bus_config, "observer") as bus:
        sub = collect(bus.session, "bifrost/test/capture/**", seen)
        sub_r = collect(bus.session, "bifrost/test/retarget/**", seen)
        with RecorderThread(
            RecorderConfig(bus=bus_config, out_dir=str(tmp_path), autostart=True, task="acceptance")
        ) as rt:
            with service_on_bus(bus, "services.retarget"):
                counts = run(
                    CaptureConfig(
                        bus=bus_config, duration_s=duration, source=SimConfig(camera_hz=30)
                    )
                )
                time.sleep(1.0)  # let the last references through
            want = len(seen)
            assert wait_for(lambda: rt.recorder.written >= want, 10)
        sub.undeclare()
        sub_r.undeclare()
    (path,) = rt.files
    rec = read_recording(path)
    keys = sorted({k for k, _ in seen})
    assert KEYPOINTS.key("test") in keys and WRIST_CAMERA.key("test", side="left") in keys
    assert REFERENCE.key("test") in keys and LOWER_BODY.key("test") in keys
    for key in keys:
        sent = [p for k, p in seen if k == key]
        got = rec.by_topic(key)
        assert [m.data for m in got] == sent, key  # in order, byte-identical
        seqs = [m.sequence for m in got]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{key}: seq gaps"
        if key in counts:
            assert seqs[0] == 1 and seqs[-1] == counts[key], f"{key}: publisher sent {counts[key]}"
    assert counts[KEYPOINTS.key("test")] > 0  # rates are benchmarks' business, not a test's
    print(
        f"\nacceptance {duration:.0f} s, every message in the file, in order, byte-identical, no"
        " seq gaps: " + ", ".join(f"{k.split('/test/')[1]}={len(rec.by_topic(k))}" for k in keys)
    )
    for m in rec.by_topic(WRIST_CAMERA.key("test", side="right"))[:3]:
        assert decode(m.data).side == "right"


def wait_for(pred, timeout_s):
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.02)
    return pred()
