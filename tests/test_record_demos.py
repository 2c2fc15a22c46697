"""deploy.record_demos: one demonstration recorded in lockstep (the real TaskSource, SKR and
mcap writer) and exported by the policy's own export."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from deploy.record_demos import RecordConfig, parse_seeds, record_episode


def test_seed_ranges_parse_and_bad_ones_say_how():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5") == [5]
    assert parse_seeds("0-2,7,1-2") == [0, 1, 2, 7]
    for bad in ("3-1", "a-b", "", "-2"):
        with pytest.raises(ConfigError, match="seed range"):
            parse_seeds(bad)
    with pytest.raises(ConfigError, match="available tasks"):
        RecordConfig(task="juggle")


def test_offline_episode_is_recorded_and_exported(tmp_path):
    from services.policy.dataset import ExportConfig, export_recordings
    from services.policy.store import Store
    from services.recorder.reader import read_recording

    cfg = RecordConfig(task="pick_place", seeds="0", image_size=32, lead_in_s=0.5)
    path = tmp_path / "rec" / "pick_place_seed0000_000.mcap"
    r = record_episode(cfg, 0, path, t0_ns=1_000_000_000_000)
    assert r.path == path and path.is_file() and r.demo_success and not r.errors

    rec = read_recording(path)
    assert rec.finalized
    counts: dict[str, int] = {}
    for m in rec.messages:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    kp = "bifrost/g1/capture/keypoints"
    # One reference, q_low, gripper state and command per keypoint frame (capture's 90 Hz).
    for key in ("capture/gripper", "retarget/reference", "retarget/q_low", "retarget/gripper"):
        assert counts[f"bifrost/g1/{key}"] == counts[kp] == r.frames
    assert counts["bifrost/g1/capture/camera/left"] == counts["bifrost/g1/capture/camera/right"]
    stamps = np.array([m.publish_time_ns for m in rec.messages if m.topic == kp])
    assert np.all(np.diff(stamps) == pytest.approx(1e9 / 90, abs=1))
    meta = dict(rec.metadata)
    assert meta["bifrost.episode"]["seed"] == "0"
    assert meta["bifrost.episode"]["operator"] == "scripted"
    assert meta["bifrost.episode_end"]["demo_success"] == "true"

    report = export_recordings(
        ExportConfig(
            recordings=(str(path),),
            out=str(tmp_path / "store"),
            image_size=32,
            validity_bounds={"max_limit_fraction": 1.0},
            max_dropped_fraction=0.4,
        ),
        progress=False,
    )
    assert report["kept"] == [str(path)], report["skipped"]
    store = Store(tmp_path / "store")
    rows = report["rows"]
    assert rows > 0.9 * r.duration_s * 30  # the export's 30 Hz grid over the episode
    assert store.all("img_left").shape == (rows, 32, 32, 3)
    assert store.all("image_ok").sum() > 0.6 * rows
    assert store.all("img_left")[store.all("image_ok")].std() > 5  # rendered, not blank
