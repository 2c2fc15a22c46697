"""A small synthetic task whose correct action depends on the image (learning checks).

Each episode shows a red blob at a random place in both wrist images; the blob's
position sets the direction and speed of the left TCP's motion in the pelvis frame
(image u -> pelvis y, image v -> pelvis z) and the left gripper width. Pelvis, feet and
the right TCP stay put. q_low carries the episode's progress (the knees bend over time),
which tells how much of the motion is left. A mean-action baseline cannot know the
direction; a policy that reads the image can.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.geometry import quat_from_mat
from services.policy.store import StoreWriter

__all__ = ["blob_image", "write_synthetic_store"]

# Keypoint rest positions in the pelvis frame [m]: pelvis, left foot, right foot, left TCP, right
# TCP.
REST_M = np.array(
    [[0, 0, 0], [0, 0.1, -0.75], [0, -0.1, -0.75], [0.3, 0.2, 0.1], [0.3, -0.2, 0.1]], float
)


def blob_image(u: float, v: float, size: int, rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 image: noisy grey background, red disc centred at (u, v) in [0, 1]^2."""
    img = rng.integers(90, 130, (size, size, 3)).astype(np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    disc = (xx - u * size) ** 2 + (yy - v * size) ** 2 <= (size / 7) ** 2
    img[disc] = (220, 30, 30)
    return img


def write_synthetic_store(
    path: str | Path,
    episodes: int = 48,
    rows: int = 16,
    image_size: int = 64,
    dt_s: float = 1 / 30,
    seed: int = 0,
    overwrite: bool = True,
) -> Path:
    """Write a store of the synthetic task (K5 keypoints, world = pelvis at the origin)."""
    rng = np.random.default_rng(seed)
    writer = StoreWriter(
        path,
        chunk_len=64,
        overwrite=overwrite,
        attrs={"synthetic": "blob", "num_keypoints": 5, "step_dt_s": dt_s},
    )
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    world_r = np.array(
        [[c, -s, 0], [s, c, 0], [0, 0, 1.0]]
    )  # the pelvis frame sits rotated in the world
    world_p = np.array([0.5, -0.2, 0.8])
    quat = np.tile(quat_from_mat(world_r), (rows, 5, 1))
    for _ in range(episodes):
        u, v = rng.uniform(0.2, 0.8, 2)
        vel = 0.6 * np.array([0.0, u - 0.5, 0.5 - v])  # [m/s] in the pelvis frame
        t = np.arange(rows) * dt_s
        local = np.repeat(REST_M[None], rows, axis=0)
        local[:, 3] += t[:, None] * vel
        pos = local @ world_r.T + world_p
        width = np.stack([np.full(rows, 0.02 + 0.06 * u), np.full(rows, 0.05)], axis=1)
        progress = t / t[-1] if rows > 1 else t
        q_low = np.zeros((rows, 15))
        q_low[:, 3] = q_low[:, 9] = 0.3 + 0.6 * progress  # knees
        q_low[:, 0] = q_low[:, 6] = -0.15 - 0.3 * progress  # hip pitch
        writer.append_episode(
            {
                "stamp_ns": (t * 1e9).astype(np.int64),
                "image_ok": np.ones(rows, bool),
                "img_left": np.stack([blob_image(u, v, image_size, rng) for _ in range(rows)]),
                "img_right": np.stack([blob_image(1 - u, v, image_size, rng) for _ in range(rows)]),
                "q_low": q_low,
                "kp_pos": pos,
                "kp_quat": quat,
                "gripper": width,
            }
        )
    return writer.close()


def learning_check(
    workdir: str | Path,
    steps: int = 800,
    episodes: int = 48,
    rows: int = 24,
    image_size: int = 64,
    horizon: int = 48,
    prediction_type: str = "sample",
    down_dims: tuple[int, ...] = (64, 128, 256),
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    num_threads: int = 1,
    progress: bool = False,
) -> dict:
    """Train on the blob task and compare held-out chunk errors with the mean-action baseline.

    Errors are the mean Euclidean error [m] of the decoded keypoint translations over the
    chunk (all 5 keypoints; and the image-dependent left TCP alone) on held-out episodes.
    """
    import torch

    from services.policy.config import PolicyConfig, TrainConfig
    from services.policy.dataset import PolicyDataset, split_episodes
    from services.policy.store import Store
    from services.policy.train import load_policy, train

    workdir = Path(workdir)
    store_path = write_synthetic_store(workdir / "store", episodes, rows, image_size, seed=seed)
    pcfg = PolicyConfig(
        horizon=horizon,
        image_size=image_size,
        cnn_channels=(16, 32, 32, 32)[: max(1, int(np.log2(image_size)) - 3)],
        feature_dim=64,
        down_dims=down_dims,
        step_embed_dim=64,
        inference_steps=8,
        prediction_type=prediction_type,
    )
    cfg = TrainConfig(
        dataset=str(store_path),
        out=str(workdir / "run"),
        policy=pcfg,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=min(50, steps // 10),
        resume=False,
        ckpt_every=10**9,
        log_every=max(steps // 10, 1),
        num_threads=num_threads,
        val_fraction=0.2,
        seed=seed,
        device="cpu",
        # The blob's pixel position is the label: a shifting crop would blur it. Colour
        # jitter keeps it.
        crop_ratio=1.0,
    )
    summary = train(cfg, progress=progress)
    policy = load_policy(summary["checkpoint"])
    store = Store(store_path)
    train_eps, val_eps = split_episodes(len(store.episode_ends), cfg.val_fraction, seed)
    train_ds, val_ds = PolicyDataset(store, pcfg, train_eps), PolicyDataset(store, pcfg, val_eps)
    batch = {
        k: torch.stack([val_ds[i][k] for i in range(len(val_ds))])
        for k in ("images", "q_low", "action")
    }
    pred = (
        policy.sample(
            batch["images"], batch["q_low"], generator=torch.Generator().manual_seed(seed)
        )
        .double()
        .numpy()
    )
    target = batch["action"].double().numpy()
    mean = np.broadcast_to(train_ds.actions.mean(axis=0), target.shape)
    ti = train_ds.layout.translation_idx

    def err(a: np.ndarray, kp: slice = slice(None)) -> float:
        d = (a[..., ti] - target[..., ti]).reshape(len(target), horizon, 5, 3)[:, :, kp]
        return float(np.linalg.norm(d, axis=-1).mean())

    return {
        "loss_first": summary["first_loss"],
        "loss_final": summary["final_loss"],
        "loss_drop_ratio": summary["first_loss"] / summary["final_loss"],
        "policy_err_m": err(pred),
        "mean_baseline_err_m": err(mean),
        "policy_left_tcp_err_m": err(pred, slice(3, 4)),
        "mean_baseline_left_tcp_err_m": err(mean, slice(3, 4)),
        "steps": steps,
        "train_samples": summary["train_samples"],
        "heldout_samples": len(val_ds),
        "prediction_type": prediction_type,
        "image_size": image_size,
        "horizon": horizon,
    }
