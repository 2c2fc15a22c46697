"""Training: augmentation, validation loss, loss plot, checkpoints, resume."""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from benchmarks.harness import ROOT
from common.errors import ConfigError
from services.policy.config import PolicyConfig, TrainConfig
from services.policy.synthetic import write_synthetic_store
from services.policy.train import augment, load_checkpoint, load_policy, rotate_views, train
from world.fisheye import FisheyeLens

TINY = PolicyConfig(
    horizon=8,
    image_size=32,
    cnn_channels=(8, 8),
    feature_dim=16,
    down_dims=(16, 32),
    step_embed_dim=16,
    train_timesteps=20,
    inference_steps=2,
)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(
        tmp_path_factory.mktemp("store") / "s", episodes=6, rows=12, image_size=32
    )


def tiny_train(store, out, **changes) -> TrainConfig:
    cfg = TrainConfig(
        dataset=str(store),
        out=str(out),
        policy=TINY,
        steps=6,
        batch_size=4,
        lr=1e-3,
        warmup_steps=1,
        ckpt_every=3,
        log_every=1,
        val_fraction=0.34,
        device="cpu",
        num_threads=1,
    )
    return dataclasses.replace(cfg, **changes)


def test_a_resumed_run_has_the_same_next_loss(store, tmp_path):
    """Resuming from the step-3 checkpoint draws the same batch, crops and noise: the losses
    of steps 4-6 equal those of the uninterrupted run."""
    full = train(tiny_train(store, tmp_path / "full"), progress=False)
    assert len(full["losses"]) == 6
    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    shutil.copy(tmp_path / "full" / "step_000003.pt", resumed_dir / "last.pt")
    resumed = train(tiny_train(store, resumed_dir), progress=False)
    assert len(resumed["losses"]) == 3
    assert resumed["losses"] == pytest.approx(full["losses"][3:], rel=1e-5)
    # The two runs' final weights agree as well.
    a, b = load_checkpoint(tmp_path / "full" / "last.pt"), load_checkpoint(resumed_dir / "last.pt")
    for name, value in a["model"].items():
        assert torch.allclose(value, b["model"][name], atol=1e-6), name
    # A run that starts afresh draws other noise for the same step: the figure is not trivial.
    other = train(tiny_train(store, tmp_path / "other", seed=1, steps=4), progress=False)
    assert other["losses"][3] != pytest.approx(full["losses"][3], rel=1e-5)


def test_run_directory_holds_curves_checkpoints_and_the_best(store, tmp_path):
    out = tmp_path / "run"
    summary = train(tiny_train(store, out), progress=False)
    for name in ("last.pt", "step_000003.pt", "step_000006.pt", "best.pt", "losses.png"):
        assert (out / name).is_file(), name
    history = json.loads((out / "losses.json").read_text())
    assert [r["step"] for r in history] == list(range(1, 7))
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["val_loss"]) for r in history)
    assert all(r["eta_s"] >= 0 for r in history) and history[-1]["eta_s"] == 0
    best = load_checkpoint(out / "best.pt")
    assert best["best_val_loss"] == pytest.approx(min(r["val_loss"] for r in history))
    assert best["step"] == min(history, key=lambda r: r["val_loss"])["step"]
    assert summary["val_samples"] > 0 and summary["best_val_loss"] == best["best_val_loss"]
    png = cv2.imread(str(out / "losses.png"))
    assert png is not None and png.shape[2] == 3
    assert (png != 255).any(axis=2).mean() > 0.01  # curves and axes drawn, not a blank page
    policy = load_policy(out / "best.pt")
    assert policy.cfg == TINY


def test_augment_crops_and_jitters_deterministically():
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.integers(0, 256, (2, 2, 3, 32, 32), dtype=np.uint8))
    cfg = tiny_train("s", "o")
    a = augment(images, cfg, torch.Generator().manual_seed(3))
    b = augment(images, cfg, torch.Generator().manual_seed(3))
    c = augment(images, cfg, torch.Generator().manual_seed(4))
    assert a.shape == images.shape and a.dtype == torch.float32
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert float(a.min()) >= 0.0 and float(a.max()) <= 255.0
    off = dataclasses.replace(
        cfg, crop_ratio=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0
    )
    assert torch.allclose(
        augment(images, off, torch.Generator().manual_seed(3)), images.float(), atol=1e-3
    )
    # A crop alone: the image is a resized window, so a flat image stays flat.
    flat = torch.full((1, 1, 3, 32, 32), 100, dtype=torch.uint8)
    crop_only = dataclasses.replace(off, crop_ratio=0.8)
    assert torch.allclose(augment(flat, crop_only, torch.Generator().manual_seed(0)), flat.float())
    # Brightness alone scales every pixel of an image by one factor within its range.
    bright = dataclasses.replace(off, brightness=0.3)
    ratio = augment(flat, bright, torch.Generator().manual_seed(0)) / 100.0
    assert torch.allclose(ratio, ratio.flatten()[0]) and 0.7 <= float(ratio.flatten()[0]) <= 1.3


def _turn_about_y(deg: float) -> torch.Tensor:
    a = np.radians(deg)
    return torch.tensor(
        [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]],
        dtype=torch.float32,
    )


def test_a_turned_view_moves_the_scene_by_the_lens_focal_length_times_the_angle():
    lens = FisheyeLens(size_px=96)
    dot = torch.zeros(1, 3, 96, 96)
    dot[..., 47:49, 47:49] = 255.0  # a 2x2 dot on the optical axis
    centred = np.arange(96) + 0.5 - 48.0
    for deg in (4.0, -10.0):
        out = rotate_views(dot, _turn_about_y(deg)[None], lens.fov_deg)[0, 0]
        w = out / out.sum()
        x, y = (
            float((w.sum(0) * torch.from_numpy(centred)).sum()),
            float((w.sum(1) * torch.from_numpy(centred)).sum()),
        )
        assert x == pytest.approx(-lens.focal_px * np.radians(deg), abs=0.05)
        assert y == pytest.approx(0.0, abs=0.05)
    same = rotate_views(dot, torch.eye(3)[None], lens.fov_deg)
    assert torch.allclose(same, dot, atol=0.01)


def test_view_jitter_turns_each_view_by_at_most_its_bound():
    lens = FisheyeLens(size_px=64)
    dot = torch.zeros(1, 1, 3, 64, 64)
    dot[..., 31:33, 31:33] = 255.0
    off = dataclasses.replace(
        tiny_train("s", "o"), crop_ratio=1.0, brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0
    )
    jitter = dataclasses.replace(off, view_jitter_deg=12.0, fisheye_fov_deg=lens.fov_deg)
    centred = torch.from_numpy(np.arange(64) + 0.5 - 32.0).float()
    moved = []
    for seed in range(40):
        out = augment(dot, jitter, torch.Generator().manual_seed(seed))[0, 0, 0]
        w = out / out.sum()
        moved.append(float(torch.hypot((w.sum(0) * centred).sum(), (w.sum(1) * centred).sum())))
    # Off the axis a turn about the optical axis moves nothing: the dot moves by at most f·12°.
    assert max(moved) <= lens.focal_px * np.radians(12.0) + 0.1
    assert max(moved) > 0.5 * lens.focal_px * np.radians(12.0)
    with pytest.raises(ConfigError, match="fisheye_fov_deg"):
        dataclasses.replace(off, fisheye_fov_deg=200.0)
    with pytest.raises(ConfigError, match="view_jitter_deg"):
        dataclasses.replace(off, view_jitter_deg=-1.0)


def test_a_stopped_training_command_keeps_its_last_step(store, tmp_path):
    """SIGTERM during ``python -m services.policy.train``: the step under way finishes,
    ``last.pt`` holds it, the process exits with 128 + 15 and says how to resume."""
    out = tmp_path / "stopped"
    args = [
        "--dataset", str(store), "--out", str(out), "--steps", "100000", "--batch-size", "4",
        "--log-every", "1", "--ckpt-every", "100000", "--val-fraction", "0.34",
        "--device", "cpu", "--num-threads", "1", "--policy.horizon", "8",
        "--policy.image-size", "32", "--policy.cnn-channels", "8", "8",
        "--policy.feature-dim", "16", "--policy.down-dims", "16", "32",
        "--policy.step-embed-dim", "16", "--policy.train-timesteps", "20",
        "--policy.inference-steps", "2",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.policy.train", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # the first logged step: training runs
            if line.startswith("step "):
                break
        assert not (out / "last.pt").exists()  # no interval checkpoint before the signal
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["stopped"] and summary["steps"] >= 1
    assert load_checkpoint(out / "last.pt")["step"] == summary["steps"]
    assert "SIGTERM" in stderr and "the same command resumes" in stderr


def test_the_training_command_prints_progress_with_an_eta(store, tmp_path):
    """``python -m services.policy.train``: a line per logged step with the losses, s/step and
    the ETA; the loss plot and the summary JSON at the end."""
    out = tmp_path / "cli"
    args = [
        "--dataset", str(store), "--out", str(out), "--steps", "4", "--batch-size", "4",
        "--log-every", "2", "--ckpt-every", "2", "--val-fraction", "0.34", "--device", "cpu",
        "--num-threads", "1", "--policy.horizon", "8", "--policy.image-size", "32",
        "--policy.cnn-channels", "8", "8", "--policy.feature-dim", "16",
        "--policy.down-dims", "16", "32", "--policy.step-embed-dim", "16",
        "--policy.train-timesteps", "20", "--policy.inference-steps", "2",
    ]  # fmt: skip
    run = subprocess.run(
        [sys.executable, "-m", "services.policy.train", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    lines = [line for line in (run.stdout + run.stderr).splitlines() if line.startswith("step ")]
    assert [line.split()[1] for line in lines] == ["2/4", "4/4"]
    assert all("val" in line and "s/step" in line and "ETA" in line for line in lines)
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 4 and (out / "losses.png").is_file()
    with pytest.raises(ConfigError, match="dinov2-weights"):
        train(
            tiny_train(
                store, tmp_path / "d", policy=dataclasses.replace(TINY, encoder="dinov2_vits14")
            )
        )
