"""Training CLI: ``python -m services.policy.train --dataset data/store --out runs/p1``.

Deterministic given the seed: model init, the per-epoch batch order and the per-step
diffusion noise all derive from it, so a resumed run draws the same batches and noise
as an uninterrupted one. Checkpoints are plain dicts of tensors and builtins (config,
model, EMA, optimizer, normalizers, step) written with ``torch.save`` and read back with
``torch.load(weights_only=True)``: no arbitrary pickle.
"""

from __future__ import annotations

import dataclasses
import json
import math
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

__all__ = ["collate", "load_checkpoint", "load_policy", "resolve_device", "train"]

CKPT_FORMAT = "bifrost.policy.ckpt/1"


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
    model = DiffusionPolicy(
        pcfg,
        Normalizer.from_state_dict(norms["action"]),
        Normalizer.from_state_dict(norms["q_low"]),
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


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Train (or resume) a policy; returns a summary (losses, steps, paths)."""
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
    model = DiffusionPolicy(cfg.policy, action_norm, q_low_norm).to(device)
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
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        opt.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
    norms = {"action": action_norm.state_dict(), "q_low": q_low_norm.state_dict()}
    cfg_dict = dataclasses.asdict(cfg)

    def checkpoint(at: int) -> None:
        state = {
            "format": CKPT_FORMAT,
            "config": cfg_dict,
            "step": at,
            "model": model.state_dict(),
            "ema": ema.state_dict(),
            "optimizer": opt.state_dict(),
            "normalizers": norms,
        }
        _save(last, state)

    val_batch = None
    if val_ds is not None and len(val_ds):
        idx = torch.randperm(len(val_ds), generator=torch.Generator().manual_seed(cfg.seed))[
            : cfg.batch_size
        ]
        val_batch = collate([val_ds[int(i)] for i in idx], device)
    metrics_path = out / "metrics.jsonl"
    n = len(train_ds)
    per_epoch = max(n // cfg.batch_size, 1)
    losses: list[float] = []
    first_losses: list[float] = []
    t0 = time.monotonic()
    bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", disable=not progress)
    model.train()
    while step < cfg.steps:
        epoch, k = divmod(step, per_epoch)
        order = _epoch_order(n, cfg.seed, epoch)
        idx = order[k * cfg.batch_size : (k + 1) * cfg.batch_size]
        batch = collate([train_ds[int(i)] for i in idx], device)
        gen = torch.Generator(device=device).manual_seed(cfg.seed * 1_000_003 + step)
        factor = _lr_factor(step, cfg.steps, cfg.warmup_steps)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * factor * g["lr_scale"]
        loss = model.loss(batch["images"], batch["q_low"], batch["action"], generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(model)
        step += 1
        losses.append(float(loss.detach()))
        if len(first_losses) < 20:
            first_losses.append(float(loss.detach()))
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            rec = {
                "step": step,
                "loss": float(np.mean(losses[-cfg.log_every :])),
                "lr": cfg.lr * factor,
                "elapsed_s": round(time.monotonic() - t0, 2),
            }
            if val_batch is not None:
                with torch.no_grad():
                    vg = torch.Generator(device=device).manual_seed(cfg.seed)
                    rec["val_loss"] = float(
                        ema.model.loss(
                            val_batch["images"],
                            val_batch["q_low"],
                            val_batch["action"],
                            generator=vg,
                        )
                    )
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            with open(metrics_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            checkpoint(step)
    bar.close()
    window = max(1, min(50, len(losses) // 4)) if losses else 1
    return {
        "steps": step,
        "checkpoint": str(last),
        "first_loss": float(np.mean(first_losses)) if first_losses else float("nan"),
        "final_loss": float(np.mean(losses[-window:])) if losses else float("nan"),
        "train_samples": n,
        "val_samples": len(val_ds) if val_ds is not None else 0,
    }


def main(argv=None) -> None:
    import tyro

    cfg = tyro.cli(TrainConfig, args=argv)
    try:
        summary = train(cfg)
    except BifrostError as err:
        raise SystemExit(f"error: {err}") from None
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
