"""Acceptance 4: latency calibration recovers injected delays; latency-matched scheduling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from services.policy.calibrate import (
    decode_timecode,
    estimate_camera_latency,
    estimate_delay,
    timecode_image,
)
from services.policy.latency import LatencyCalibration, history_stamps_ns, schedule_steps


def gripper_like(rng, delay_s, duration_s=20.0):
    """Open/close width commands at 30 Hz; encoder at 100 Hz with jitter, noise and 0.1 mm steps."""
    t_cmd = np.arange(0, duration_s, 1 / 30)
    levels = rng.uniform(0.0, 0.09, int(duration_s / 0.7) + 2)
    cmd = levels[(t_cmd / 0.7).astype(int)]
    cmd = np.convolve(cmd, np.ones(5) / 5, mode="same")  # the gripper's rate limit
    t_meas = np.sort(
        np.arange(0, duration_s, 0.01)
        + rng.normal(0, 0.001, int(duration_s / 0.01 + 0.5))[: len(np.arange(0, duration_s, 0.01))]
    )
    meas = np.interp(t_meas - delay_s, t_cmd, cmd) + rng.normal(0, 2e-4, len(t_meas))
    return t_cmd, cmd, t_meas, np.round(meas / 1e-4) * 1e-4


def robot_like(rng, delay_s, duration_s=20.0):
    """A joint commanded at 50 Hz with a multi-sine; encoder read at 500 Hz with noise."""
    t_cmd = np.arange(0, duration_s, 0.02)
    freqs, phases = rng.uniform(0.2, 3.0, 6), rng.uniform(0, 2 * np.pi, 6)
    sig = lambda t: 0.3 * np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None]).sum(0)  # noqa: E731
    t_meas = np.arange(0, duration_s, 0.002) + rng.uniform(0, 0.002)
    return t_cmd, sig(t_cmd), t_meas, sig(t_meas - delay_s) + rng.normal(0, 0.002, len(t_meas))


@pytest.mark.parametrize("delay_s", [0.012, 0.047, 0.133])
def test_signal_delay_recovered_within_5ms(delay_s):
    rng = np.random.default_rng(int(delay_s * 1000))
    for make in (gripper_like, robot_like):
        est = estimate_delay(*make(rng, delay_s), max_lag_s=0.4)
        assert abs(est.delay_s - delay_s) <= 0.005, (make.__name__, est)
        assert est.peak > 0.5


def test_timecode_round_trip_and_camera_latency():
    rng = np.random.default_rng(0)
    for t in (0, 1, 12345, 2**31 + 7, 1_700_000_000_123):
        assert decode_timecode(timecode_image(t)) == t % 2**32
    true_latency, refresh = 0.0734, 1 / 60
    src = np.array([[0, 0], [480, 0], [480, 480], [0, 480]], np.float32)
    frames = []
    t0_ms = 1_700_000_000_000
    for i in range(60):
        t_cap = t0_ms * 1e-3 + i / 30 + rng.uniform(0, 1 / 30)  # when the camera exposes [s]
        shown = t0_ms * 1e-3 + np.floor((t_cap - t0_ms * 1e-3) / refresh) * refresh  # refresh start
        img = timecode_image(int(round(shown * 1000)))
        dst = src + rng.uniform(-40, 40, (4, 2)).astype(np.float32) + np.array([80, 40], np.float32)
        cam = cv2.warpPerspective(
            img, cv2.getPerspectiveTransform(src, dst), (640, 560), borderValue=30
        )
        cam = cv2.GaussianBlur(cam, (5, 5), 1.2).astype(float) * rng.uniform(0.6, 1.0) + rng.normal(
            0, 6, cam.shape
        )
        cam = cv2.cvtColor(np.clip(cam, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
        ok, jpg = cv2.imencode(".jpg", cam, [cv2.IMWRITE_JPEG_QUALITY, 70])
        frames.append((int((t_cap + true_latency) * 1e9), cv2.imdecode(jpg, cv2.IMREAD_COLOR)))
    est, n = estimate_camera_latency(frames, refresh)
    print(
        f"camera latency {est * 1e3:.2f} ms (true {true_latency * 1e3:.1f} ms), {n}/60 frames"
        " decoded"
    )
    assert n >= 50
    assert abs(est - true_latency) <= 0.005, est


def test_schedule_drops_past_steps_and_leads_by_robot_latency():
    t_obs, dt = 1_000_000_000, 1 / 30
    # Chunk ready 100 ms after the observation; the robot needs 50 ms to act.
    sched = schedule_steps(
        t_obs, 48, dt, now_ns=t_obs + 100_000_000, robot_action_s=0.05, max_steps=8
    )
    due = t_obs + (np.arange(48) + 1) * dt * 1e9
    send = due - 50_000_000
    expect = np.flatnonzero(send > t_obs + 100_000_000)
    assert sched.dropped == 48 - len(expect) == 4
    assert np.array_equal(sched.keep, expect[:8])
    assert np.allclose(sched.send_ns, send[expect[:8]], atol=1)
    h = history_stamps_ns(t_obs, 3, dt)
    assert h[-1] == t_obs and np.allclose(np.diff(h), dt * 1e9, atol=1)


def test_calibration_file_round_trip(tmp_path):
    cal = LatencyCalibration(camera_s=0.07, gripper_s=0.03, robot_action_s=0.12, policy_s=0.08)
    path = cal.save(tmp_path / "latency.json", notes="bench")
    assert LatencyCalibration.load(path) == cal
    (tmp_path / "bad.json").write_text('{"camera_ms": 70}')
    with pytest.raises(ConfigError, match="valid"):
        LatencyCalibration.load(tmp_path / "bad.json")
