"""Training CLI: ``python -m services.policy.train --dataset data/store --out runs/p1``.

Deterministic given the seed: model init, the per-epoch batch order, the per-step image
augmentation and the per-step diffusion noise all derive from it, so a resumed run draws
the same batches, crops and noise as an uninterrupted one (its next loss is the same).

Augmentation (training batches only; validation and deployment see the full frame): each
camera's view turned by a random rotation of up to ``view_jitter_deg`` (the fisheye
re-projected, :func:`rotate_views`), then, as Diffusion Policy and UMI do, a random crop of
``crop_ratio`` of the side, resized back, then colour jitter (brightness, contrast,
saturation factors and a hue rotation drawn per image), in torch; and Gaussian noise of
``q_low_noise_rad`` on the q_low history.

Run directory: ``last.pt`` (every ``ckpt_every`` steps, at the end, and when the command
is stopped by SIGTERM or SIGINT: the step under way finishes, ``last.pt`` is written, and
the process exits with status 128 + the signal's number; the same command resumes),
``step_XXXXXX.pt``
(the same interval, kept), ``best.pt`` (lowest validation loss so far), ``metrics.jsonl``
(one record per ``log_every`` steps), ``losses.json`` and ``losses.png`` (the train and
validation loss curves). Checkpoints are plain dicts of tensors and builtins (config,
model, EMA, optimizer, normalizers, step, loss history) written with ``torch.save`` and
read back with ``torch.load(weights_only=True)``: no arbitrary pickle.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.errors import BifrostError, ConfigError
from services.policy.config import PolicyConfig, TrainConfig, from_dict
from services.policy.dataset import PolicyDataset, fit_normalizers, split_episodes
from services.policy.diffusion import EMA, DiffusionPolicy
from services.policy.normalizer import Normalizer
from services.policy.store import Store

__all__ = [
    "augment",
    "collate",
    "load_checkpoint",
    "load_policy",
    "plot_losses",
    "resolve_device",
    "rotate_views",
    "train",
]

#: /2: the pelvis's rotation in the heading frame (services.policy.action); /1 was relative.
CKPT_FORMAT = "bifrost.policy.ckpt/2"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            f"device {name!r} asked for but CUDA is not available; valid here: cpu, auto"
        )
    return torch.device(name)


def collate(
    samples: list[dict[str, torch.Tensor]], device: torch.device
) -> dict[str, torch.Tensor]:
    return {
        k: torch.stack([s[k] for s in samples]).to(device, non_blocking=True) for k in samples[0]
    }


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"checkpoint {path} does not exist; train one with `python -m services.policy.train`"
        )
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if ckpt.get("format") == "bifrost.policy.ckpt/1":
        raise ConfigError(
            f"{path} predicts the pelvis's rotation relative to its query pose (format"
            f" bifrost.policy.ckpt/1); this version reads it in the heading frame"
            f" ({CKPT_FORMAT}): retrain it"
        )
    if ckpt.get("format") != CKPT_FORMAT:
        raise ConfigError(
            f"{path} is not a policy checkpoint (format {ckpt.get('format')!r}, expected"
            f" {CKPT_FORMAT})"
        )
    return ckpt


def load_policy(
    path: str | Path, device: str | torch.device = "cpu", use_ema: bool = True
) -> DiffusionPolicy:
    """The trained policy (EMA weights by default) in eval mode."""
    ckpt = load_checkpoint(path)
    pcfg = from_dict(PolicyConfig, ckpt["config"]["policy"])
    pcfg = dataclasses.replace(pcfg, dinov2_weights=None)  # the checkpoint holds every weight
    norms = ckpt["normalizers"]
    if "keypoint_box" not in ckpt:
        raise ConfigError(
            f"{path} holds no keypoint_box (where the demonstrations put each keypoint); resume"
            " its run with this version (`python -m services.policy.train --out RUN_DIR`)"
        )
    model = DiffusionPolicy(
        pcfg,
        Normalizer.from_state_dict(norms["action"]),
        Normalizer.from_state_dict(norms["q_low"]),
        ckpt["keypoint_box"].double().numpy(),
    )
    model.load_state_dict(ckpt["ema"]["model"] if use_ema else ckpt["model"])
    return model.to(resolve_device(str(device)) if isinstance(device, str) else device).eval()


def _lr_factor(step: int, total: int, warmup: int) -> float:
    warm = min(1.0, (step + 1) / max(warmup, 1))
    return warm * 0.5 * (1.0 + math.cos(math.pi * min(step / max(total, 1), 1.0)))


def _epoch_order(n: int, seed: int, epoch: int) -> torch.Tensor:
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))


def _save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def rotate_views(images: torch.Tensor, rotations: torch.Tensor, fov_deg: float) -> torch.Tensor:
    """The views of equidistant fisheye cameras turned by ``rotations`` about their centres.

    Each output pixel's ray d (camera frame: x right, y down, z the optical axis; θ = r / f
    from the axis, f = (S / 2) / (fov / 2) [px/rad], r the pixel's distance from the image
    centre) is looked up where the original camera saw the ray R d, bilinearly; rays the
    original image does not hold come out black. A rotation about the camera's y axis by
    +α moves what the camera sees by f·α pixels towards -x.

    Args:
        images: (N, 3, S, S) float.
        rotations: (N, 3, 3) rotation matrices R.
        fov_deg: The lens's field of view across the image side through its centre [deg].

    Returns:
        (N, 3, S, S) float.
    """
    n, _, size, _ = images.shape
    f = (size / 2) / (math.radians(fov_deg) / 2)
    c = torch.arange(size, device=images.device, dtype=images.dtype) + 0.5 - size / 2
    y, x = torch.meshgrid(c, c, indexing="ij")
    theta, phi = torch.hypot(x, y) / f, torch.atan2(y, x)
    ray = torch.stack(
        (torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)),
        dim=-1,
    )  # (S, S, 3)
    src = torch.einsum("nij,hwj->nhwi", rotations.to(images), ray)
    r = f * torch.acos(src[..., 2].clamp(-1.0, 1.0))
    phi_s = torch.atan2(src[..., 1], src[..., 0])
    grid = torch.stack((r * torch.cos(phi_s), r * torch.sin(phi_s)), dim=-1) * (2.0 / size)
    return torch.nn.functional.grid_sample(
        images, grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )


def _random_rotations(n: int, max_deg: float, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations about axes uniform on the sphere by angles uniform in
    [0, ``max_deg``] (Rodrigues' formula)."""
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=generator), dim=1)
    angle = torch.rand(n, generator=generator) * math.radians(max_deg)
    k = torch.zeros(n, 3, 3)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return torch.eye(3) + s * k + (1.0 - c) * (k @ k)


def augment(images: torch.Tensor, cfg: TrainConfig, generator: torch.Generator) -> torch.Tensor:
    """Randomly turned, cropped and colour-jittered copies of a batch of camera images.

    Args:
        images: (B, C, 3, S, S) uint8 or float RGB in [0, 255].
        cfg: ``view_jitter_deg`` (each camera's view turned by up to that much about a
            random axis, :func:`rotate_views` with ``fisheye_fov_deg``; 0: off),
            ``crop_ratio`` (crop side / S; 1: no crop), ``brightness``, ``contrast``,
            ``saturation`` (each factor drawn uniformly in [1 - j, 1 + j]) and ``hue``
            (a rotation of the chroma plane by up to ±hue·π [rad]).
        generator: Draws every random number (a CPU generator).

    Returns:
        (B, C, 3, S, S) float32 in [0, 255].
    """
    b, c, _, size, _ = images.shape
    x = images.reshape(b * c, 3, size, size).float()
    n = b * c
    rand = lambda *shape: torch.rand(*shape, generator=generator).to(x.device)  # noqa: E731
    if cfg.view_jitter_deg > 0:
        turns = _random_rotations(n, cfg.view_jitter_deg, generator)
        x = rotate_views(x, turns, cfg.fisheye_fov_deg)
    crop = max(1, round(cfg.crop_ratio * size))
    if crop < size:
        off = (rand(n, 2) * (size - crop + 1)).long().clamp_(max=size - crop)
        rows = off[:, :1] + torch.arange(crop, device=x.device)  # (n, crop)
        cols = off[:, 1:] + torch.arange(crop, device=x.device)
        x = x[
            torch.arange(n, device=x.device)[:, None, None, None],
            torch.arange(3, device=x.device)[None, :, None, None],
            rows[:, None, :, None],
            cols[:, None, None, :],
        ]
        x = torch.nn.functional.interpolate(
            x, size=(size, size), mode="bilinear", align_corners=False
        )
    factor = lambda j: 1.0 + j * (2.0 * rand(n, 1, 1, 1) - 1.0)  # noqa: E731
    x = x * factor(cfg.brightness)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * factor(cfg.contrast) + mean
    gray = (0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:]).expand_as(x)
    x = gray + (x - gray) * factor(cfg.saturation)
    if cfg.hue > 0:  # rotate (I, Q) of YIQ: the luma stays, the colour turns
        angle = (2.0 * rand(n) - 1.0) * cfg.hue * math.pi
        to_yiq = torch.tensor(
            [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
            device=x.device,
        )
        rot = torch.zeros(n, 3, 3, device=x.device)
        rot[:, 0, 0] = 1.0
        rot[:, 1, 1], rot[:, 1, 2] = torch.cos(angle), -torch.sin(angle)
        rot[:, 2, 1], rot[:, 2, 2] = torch.sin(angle), torch.cos(angle)
        m = torch.linalg.inv(to_yiq) @ rot @ to_yiq  # (n, 3, 3)
        x = torch.einsum("nij,njhw->nihw", m, x)
    return x.clamp_(0.0, 255.0).reshape(b, c, 3, size, size)


def plot_losses(
    history: list[dict], path: str | Path, size_px: tuple[int, int] = (800, 480)
) -> None:
    """The train and validation loss curves (log scale) as a PNG, drawn with OpenCV."""
    import cv2

    w, h = size_px
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 30, 50
    series = {
        "train": [(r["step"], r["loss"]) for r in history if np.isfinite(r.get("loss", np.nan))],
        "val": [
            (r["step"], r["val_loss"]) for r in history if np.isfinite(r.get("val_loss", np.nan))
        ],
    }
    points = [p for s in series.values() for p in s if p[1] > 0]
    cv2.putText(
        img, "loss (log scale) vs step", (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1
    )
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    if points:
        steps = np.array([p[0] for p in points], float)
        logs = np.log10([p[1] for p in points])
        s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)
        l0, l1 = logs.min(), max(logs.max(), logs.min() + 1e-3)
        to_px = lambda st, lg: (  # noqa: E731
            int(left + (st - s0) / (s1 - s0) * (w - left - right)),
            int(h - bottom - (lg - l0) / (l1 - l0) * (h - top - bottom)),
        )
        for value in (l0, l1):
            cv2.putText(
                img,
                f"{10**value:.3g}",
                (5, to_px(s0, value)[1] + 5),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
            )
        for value in (s0, s1):
            cv2.putText(
                img,
                f"{value:.0f}",
                (to_px(value, l0)[0] - 10, h - bottom + 20),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
            )
        for (name, pts), colour, y in zip(
            series.items(), ((200, 80, 0), (0, 0, 220)), (40, 60), strict=True
        ):
            pts = [p for p in pts if p[1] > 0]
            if pts:
                px = np.array([to_px(st, np.log10(v)) for st, v in pts], np.int32)
                cv2.polylines(img, [px.reshape(-1, 1, 2)], False, colour, 2)
                cv2.putText(
                    img, name, (w - right - 60, y + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1
                )
    cv2.imwrite(str(path), img)


def _validation_loss(
    model: DiffusionPolicy, batches: list[dict], seed: int, device: torch.device
) -> float:
    """Mean loss over fixed validation batches with fixed noise (comparable across steps)."""
    losses = []
    with torch.no_grad():
        for i, vb in enumerate(batches):
            gen = torch.Generator(device=device).manual_seed(seed * 7_919 + i)
            losses.append(float(model.loss(vb["images"], vb["q_low"], vb["action"], generator=gen)))
    return float(np.mean(losses))


def train(cfg: TrainConfig, progress: bool = True, stop: threading.Event | None = None) -> dict:
    """Train (or resume) a policy; returns a summary (losses, steps, paths, timing).

    ``stop``, once set, ends the run after the step under way, with ``last.pt`` written at
    that step (the summary's ``stopped`` is then True)."""
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    device = resolve_device(cfg.device)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    ckpt = load_checkpoint(last) if cfg.resume and last.exists() else None
    if ckpt is not None:
        pcfg = from_dict(PolicyConfig, ckpt["config"]["policy"])
        if pcfg != cfg.policy:
            print(f"resuming {last}: its policy config replaces the one given")
        cfg = dataclasses.replace(cfg, policy=pcfg)
    elif cfg.policy.encoder != "cnn" and cfg.policy.dinov2_weights is None:
        raise ConfigError(
            f"encoder {cfg.policy.encoder} trains from its pretrained weights: give"
            " --policy.dinov2-weights PATH (the official dinov2_vits14_pretrain.pth), or keep"
            " the default --policy.encoder cnn"
        )
    store = Store(cfg.dataset)
    train_eps, val_eps = split_episodes(len(store.episode_ends), cfg.val_fraction, cfg.seed)
    train_ds = PolicyDataset(store, cfg.policy, train_eps)
    val_ds = PolicyDataset(store, cfg.policy, val_eps) if val_eps else None
    if len(train_ds) == 0:
        raise ConfigError(f"{cfg.dataset} holds no training samples")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if ckpt is None:
        action_norm, q_low_norm = fit_normalizers(train_ds)
    else:
        action_norm = Normalizer.from_state_dict(ckpt["normalizers"]["action"])
        q_low_norm = Normalizer.from_state_dict(ckpt["normalizers"]["q_low"])
    keypoint_box = train_ds.keypoint_box()
    model = DiffusionPolicy(cfg.policy, action_norm, q_low_norm, keypoint_box).to(device)
    ema = EMA(model, cfg.ema_power, cfg.ema_max)
    enc = [p for p in model.encoder.parameters() if p.requires_grad]
    enc_ids = {id(p) for p in enc}
    rest = [p for p in model.parameters() if p.requires_grad and id(p) not in enc_ids]
    enc_scale = (
        cfg.encoder_lr_scale if cfg.policy.encoder != "cnn" else 1.0
    )  # the CNN trains from scratch
    groups = [{"params": rest, "lr_scale": 1.0}] + (
        [{"params": enc, "lr_scale": enc_scale}] if enc else []
    )
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.95, 0.999), weight_decay=cfg.weight_decay)
    step = 0
    history: list[dict] = []
    best_val = float("inf")
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        opt.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        history = json.loads(ckpt.get("history", "[]"))
        best_val = float(ckpt.get("best_val_loss", float("inf")))
    norms = {"action": action_norm.state_dict(), "q_low": q_low_norm.state_dict()}
    cfg_dict = dataclasses.asdict(cfg)

    def checkpoint(at: int, *paths: Path) -> None:
        state = {
            "format": CKPT_FORMAT,
            "config": cfg_dict,
            "step": at,
            "model": model.state_dict(),
            "ema": ema.state_dict(),
            "optimizer": opt.state_dict(),
            "normalizers": norms,
            "keypoint_box": torch.from_numpy(keypoint_box),
            "history": json.dumps(history),
            "best_val_loss": best_val,
        }
        for path in paths:
            _save(path, state)

    val_batches: list[dict] = []
    if val_ds is not None and len(val_ds):
        idx = torch.randperm(len(val_ds), generator=torch.Generator().manual_seed(cfg.seed))
        idx = idx[: cfg.val_batches * cfg.batch_size]
        val_batches = [
            collate([val_ds[int(i)] for i in idx[j : j + cfg.batch_size]], device)
            for j in range(0, len(idx), cfg.batch_size)
        ]
    metrics_path = out / "metrics.jsonl"
    n = len(train_ds)
    per_epoch = max(n // cfg.batch_size, 1)
    losses: list[float] = []
    first_losses: list[float] = []
    start_step = step
    t0 = time.monotonic()
    bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", disable=not progress)
    model.train()
    stopped = False
    while step < cfg.steps:
        if stop is not None and stop.is_set():
            stopped = True
            checkpoint(step, last)
            break
        epoch, k = divmod(step, per_epoch)
        order = _epoch_order(n, cfg.seed, epoch)
        idx = order[k * cfg.batch_size : (k + 1) * cfg.batch_size]
        batch = collate([train_ds[int(i)] for i in idx], device)
        aug_gen = torch.Generator().manual_seed(cfg.seed * 2_000_003 + step)
        images = augment(batch["images"], cfg, aug_gen)
        q_low = batch["q_low"]
        if cfg.q_low_noise_rad > 0:
            noise = torch.randn(q_low.shape, generator=aug_gen) * cfg.q_low_noise_rad
            q_low = q_low + noise.to(q_low.device, q_low.dtype)
        gen = torch.Generator(device=device).manual_seed(cfg.seed * 1_000_003 + step)
        factor = _lr_factor(step, cfg.steps, cfg.warmup_steps)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * factor * g["lr_scale"]
        loss = model.loss(images, q_low, batch["action"], generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(model)
        step += 1
        losses.append(float(loss.detach()))
        if len(first_losses) < 20:
            first_losses.append(float(loss.detach()))
        bar.update(1)
        improved = False
        if step % cfg.log_every == 0 or step == cfg.steps:
            elapsed = time.monotonic() - t0
            step_s = elapsed / (step - start_step)
            rec = {
                "step": step,
                "loss": float(np.mean(losses[-cfg.log_every :])),
                "lr": cfg.lr * factor,
                "elapsed_s": round(elapsed, 2),
                "step_s": round(step_s, 4),
                "eta_s": round(step_s * (cfg.steps - step), 1),
            }
            if val_batches:
                rec["val_loss"] = _validation_loss(ema.model, val_batches, cfg.seed, device)
                improved = rec["val_loss"] < best_val
                best_val = min(best_val, rec["val_loss"])
            history.append(rec)
            bar.set_postfix(
                loss=f"{rec['loss']:.4f}", val=f"{rec.get('val_loss', float('nan')):.4f}"
            )
            if progress:
                bar.write(
                    f"step {step}/{cfg.steps} loss {rec['loss']:.4f}"
                    f" val {rec.get('val_loss', float('nan')):.4f} {step_s:.2f} s/step"
                    f" ETA {rec['eta_s'] / 60:.1f} min"
                )
            with open(metrics_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            (out / "losses.json").write_text(json.dumps(history))
            plot_losses(history, out / "losses.png")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint(
                step, last, *([out / f"step_{step:06d}.pt"] if step % cfg.ckpt_every == 0 else [])
            )
        if improved:
            checkpoint(step, out / "best.pt")
    bar.close()
    window = max(1, min(50, len(losses) // 4)) if losses else 1
    elapsed = time.monotonic() - t0
    return {
        "steps": step,
        "stopped": stopped,
        "checkpoint": str(last),
        "best": str(out / "best.pt") if (out / "best.pt").exists() else None,
        "first_loss": float(np.mean(first_losses)) if first_losses else float("nan"),
        "final_loss": float(np.mean(losses[-window:])) if losses else float("nan"),
        "losses": losses,
        "best_val_loss": best_val if np.isfinite(best_val) else None,
        "train_samples": n,
        "val_samples": len(val_ds) if val_ds is not None else 0,
        "step_s": elapsed / max(step - start_step, 1),
    }


def main(argv=None) -> None:
    import tyro

    cfg = tyro.cli(TrainConfig, args=argv)
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, _frame) -> None:
        received.append(signum)
        stop.set()
        for sig in (signal.SIGTERM, signal.SIGINT):  # a second signal ends the process at once
            signal.signal(sig, signal.SIG_DFL)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    try:
        summary = train(cfg, stop=stop)
    except BifrostError as err:
        raise SystemExit(f"error: {err}") from None
    summary.pop("losses")
    print(json.dumps(summary))
    if summary["stopped"]:
        print(
            f"stopped by {signal.Signals(received[0]).name} at step {summary['steps']} of "
            f"{cfg.steps}: {summary['checkpoint']} holds it; the same command resumes",
            file=sys.stderr,
        )
        raise SystemExit(128 + received[0])


if __name__ == "__main__":
    main()
