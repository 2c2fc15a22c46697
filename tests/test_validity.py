"""Episode validity report on real mcap files (the project's writer and the real recorder), faults
injected."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.harness import run_module, wait_until
from common.bus import Bus
from common.g1 import POS_UPPER, joint_index
from common.messages import KeypointFrame
from common.topics import KEYPOINTS, REFERENCE
from services.capture.demonstrator import Demonstrator
from services.recorder.background import RecorderThread
from services.recorder.mcap_file import McapFile
from services.recorder.reader import read_recording
from services.recorder.service import RecorderConfig
from services.recorder.validity import ValidityConfig, check_episode, check_files
from tests.samples import reference, write_message

RATE_HZ = 90.0
T0_NS = 1_800_000_000 * 10**9
STAND = np.zeros(29)
STAND[[0, 6]], STAND[[3, 9]], STAND[[4, 10]] = -0.15, 0.3, -0.15


def frames(t_from_s: float = 11.0, duration_s: float = 6.0, k: int = 5):
    """Demonstrator frames (t_s, pos, quat) covering a retract, four steps back and a turn."""
    demo = Demonstrator(k)
    n = int(duration_s * RATE_HZ)
    for i in range(n):
        t = i / RATE_HZ
        pose = demo.pose_at(t_from_s + t)
        yield t, pose.pos_m.copy(), pose.quat


def write_episode(
    path: Path,
    *,
    fault=None,
    start_ns: int = T0_NS,
    duration_s: float = 6.0,
    task: str = "pick",
    operator: str = "ana",
    parts: int = 1,
) -> list[Path]:
    """An episode written with the recorder's own writer; ``fault(i, t, pos, valid, ref)`` edits
    frames."""
    files = []
    writers = []
    for p in range(parts):
        f = McapFile(path.with_name(f"{path.stem}_{p:03d}.mcap"))
        f.metadata(
            "bifrost.episode",
            {
                "episode": path.stem,
                "part": p,
                "task": task,
                "operator": operator,
                "layout": "K5",
                "started_ns": start_ns,
            },
        )
        writers.append(f)
    n = int(duration_s * RATE_HZ)
    for i, (t, pos, quat) in enumerate(frames(duration_s=duration_s)):
        valid = np.ones(5, bool)
        ref = {"joint_pos": STAND.copy(), "residual_m": np.full(5, 0.01), "converged": True}
        drop = False
        if fault is not None:
            drop = fault(i, t, pos, valid, ref) is False
        stamp = start_ns + int(t * 1e9)
        f = writers[min(parts - 1, i * parts // n)]
        if drop:
            continue
        kp = KeypointFrame(stamp_ns=stamp, pos_m=pos, quat=quat, valid=valid)
        write_message(
            f, KEYPOINTS.key("test"), kp, seq=i + 1, source="capture", log_time_ns=stamp + 1_000_000
        )
        r = reference(
            stamp,
            ref["joint_pos"],
            (pos[0, 0], pos[0, 1], 0.79),
            residual_m=ref["residual_m"],
            converged=ref["converged"],
        )
        write_message(
            f, REFERENCE.key("test"), r, seq=i + 1, source="retarget", log_time_ns=stamp + 3_000_000
        )
    for p, f in enumerate(writers):
        if p == parts - 1:
            f.metadata(
                "bifrost.episode_end",
                {
                    "episode": path.stem,
                    "part": p,
                    "stopped_ns": start_ns + int((duration_s + 0.5) * 1e9),
                },
            )
        files.append(f.close())
    return files


def one(path: Path, **kw):
    report = check_files([str(p) for p in write_episode(path, **kw)])
    assert len(report.episodes) == 1
    return report.episodes[0]


def test_clean_demonstration_is_valid_across_parts(tmp_path):
    ep = one(tmp_path / "clean", parts=2)
    assert ep.valid, ep.reasons
    assert len(ep.files) == 2 and ep.keypoint_frames == 540 and ep.reference_frames == 540
    assert ep.tracking["gaps"] == 0 and ep.jumps["count"] == 0
    assert ep.foot_sliding["phases"] >= 4  # the steps back: both feet alternate in support
    assert ep.foot_sliding["max_drift_m"] < 0.01
    assert ep.joint_limits["min_margin_rad"] > 0.1


def test_tracking_gap_and_invalid_keypoints(tmp_path):
    def gap(i, t, pos, valid, ref):
        return not 2.0 <= t < 2.5  # half a second of nothing

    ep = one(tmp_path / "gap", fault=gap)
    assert not ep.valid and ep.tracking["gaps"] == 1
    assert any("tracking gap of 0.5" in r for r in ep.reasons), ep.reasons

    def lost(i, t, pos, valid, ref):
        if 3.0 <= t < 3.6:
            valid[4] = False  # the right controller lost for 0.6 s

    ep = one(tmp_path / "lost", fault=lost)
    assert ep.tracking["invalid_by_keypoint"] == {"right_tcp": 54}
    assert any("tracking gap" in r for r in ep.reasons) and any(
        "invalid keypoints" in r for r in ep.reasons
    )


def test_keypoint_jump(tmp_path):
    def glitch(i, t, pos, valid, ref):
        if i == 200:
            pos[3] += [0.0, 0.0, 0.4]  # left TCP teleports 0.4 m for one frame

    ep = one(tmp_path / "jump", fault=glitch)
    assert ep.jumps["count"] == 2 and ep.jumps["by_keypoint"] == {"left_tcp": 2}  # out and back
    assert ep.jumps["worst"]["keypoint"] == "left_tcp"
    assert any("keypoint jump" in r for r in ep.reasons)


def test_skr_residuals_and_joint_limits(tmp_path):
    def bad_skr(i, t, pos, valid, ref):
        if i % 5 == 0:
            ref["residual_m"] = np.array(
                [0.01, 0.01, 0.01, 0.12, 0.01]
            )  # unreachable reach, 20% of frames

    ep = one(tmp_path / "skr", fault=bad_skr)
    assert ep.skr["residual_m_max"] == pytest.approx(0.12) and ep.skr[
        "bad_fraction"
    ] == pytest.approx(0.2)
    assert [r for r in ep.reasons if "SKR residual" in r] and len(ep.reasons) == 1

    knee = joint_index("left_knee_joint")

    def at_limit(i, t, pos, valid, ref):
        if t < 2.0:
            ref["joint_pos"][knee] = (
                POS_UPPER[knee] - 0.005
            )  # the human kneels deeper than the G1 can

    ep = one(tmp_path / "limit", fault=at_limit)
    assert ep.joint_limits["min_margin_rad"] == pytest.approx(0.005, abs=1e-6)
    assert ep.joint_limits["at_limit_by_joint"]["left_knee_joint"] == pytest.approx(1 / 3, abs=0.01)
    assert any("left_knee_joint" in r for r in ep.reasons) and len(ep.reasons) == 1


def test_foot_sliding_in_support(tmp_path):
    def slide(i, t, pos, valid, ref):
        if t < 1.0:
            pos[1, 0] += 0.10 * t  # left foot creeps 10 cm/s while planted, for the first second
        else:
            pos[1, 0] += 0.10

    ep = one(tmp_path / "slide", fault=slide)
    assert ep.foot_sliding["max_drift_m"] > 0.08
    assert ep.foot_sliding["worst"]["keypoint"] == "left_foot"
    assert any("foot sliding" in r for r in ep.reasons) and len(ep.reasons) == 1


def test_table_one_counts_valid_demonstrations_per_ten_minutes(tmp_path):
    files = []
    # Operator "ana": 4 episodes of 6 s, one every 60 s (reset time between), the third glitched.
    for j in range(4):
        fault = (lambda i, t, pos, valid, ref: not 1.0 <= t < 1.5) if j == 2 else None
        files += write_episode(tmp_path / f"ana{j}", fault=fault, start_ns=T0_NS + j * 60 * 10**9)
    files += write_episode(tmp_path / "ben0", start_ns=T0_NS, operator="ben")
    report = check_files([str(f) for f in files])
    groups = {g.operator: g for g in report.groups}
    ana = groups["ana"]
    assert (ana.episodes, ana.valid) == (4, 3)
    assert ana.span_s == pytest.approx(3 * 60 + 6.5)
    assert ana.valid_per_10min == pytest.approx(3 * 600 / (3 * 60 + 6.5), abs=0.01)
    assert ana.valid_in_first_10min == 3 and groups["ben"].valid == 1


def test_recorded_by_the_real_recorder_and_cli(bus_config, tmp_path):
    demo = list(frames(duration_s=1.5))
    with (
        RecorderThread(
            RecorderConfig(
                bus=bus_config, out_dir=str(tmp_path), autostart=True, task="live", operator="cli"
            )
        ) as rt,
        Bus(bus_config, "capture") as bus,
    ):
        kp, ref = bus.publisher(KEYPOINTS), bus.publisher(REFERENCE)
        t_start = time.time_ns()
        for i, (t, pos, quat) in enumerate(demo):
            stamp = t_start + int(
                t * 1e9
            )  # capture stamps: the stream's own clock, not send jitter
            valid = np.ones(5, bool)
            if i == 60:
                pos[0] += [1.0, 0.0, 0.0]  # pelvis glitch
            kp.put(KeypointFrame(stamp_ns=stamp, pos_m=pos, quat=quat, valid=valid))
            ref.put(reference(stamp, STAND, residual_m=np.full(5, 0.01)))
            time.sleep(1 / 180)
        wait_until(lambda: rt.recorder.written >= 2 * len(demo) * 0.9, 5.0, period_s=0.01)
    (path,) = rt.files
    rec = read_recording(path)
    ep = check_episode([rec], ValidityConfig(require_reference=False))
    assert ep.operator == "cli" and ep.keypoint_frames == len(rec.by_topic(KEYPOINTS.key("test")))
    assert ep.jumps["by_keypoint"] == {"pelvis": 2}
    out = run_module(
        "services.recorder.validity", str(path), "--json", "--no-require-reference", timeout_s=60
    )
    assert out.returncode == 1, out.stderr  # 1: an invalid episode
    doc = json.loads(out.stdout)
    assert (
        doc["total"] == 1
        and doc["valid"] == 0
        and "keypoint jump" in doc["episodes"][0]["reasons"][0]
    )
    out = run_module("services.recorder.validity", str(path), "--max-jumps", "2", timeout_s=60)
    assert "no SKR references" not in out.stdout and "per 10 min" in out.stdout
