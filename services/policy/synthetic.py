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

# Keypoint rest positions in the pelvis frame [m]: pelvis, left foot, right foot, left TCP, right TCP.
REST_M = np.array([[0, 0, 0], [0, 0.1, -0.75], [0, -0.1, -0.75], [0.3, 0.2, 0.1], [0.3, -0.2, 0.1]], float)


def blob_image(u: float, v: float, size: int, rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 image: noisy grey background, red disc centred at (u, v) in [0, 1]^2."""
    img = rng.integers(90, 130, (size, size, 3)).astype(np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    disc = (xx - u * size) ** 2 + (yy - v * size) ** 2 <= (size / 7) ** 2
    img[disc] = (220, 30, 30)
    return img


def write_synthetic_store(path: str | Path, episodes: int = 48, rows: int = 16, image_size: int = 64,
                          dt_s: float = 1 / 30, seed: int = 0, overwrite: bool = True) -> Path:
    """Write a store of the synthetic task (K5 keypoints, world = pelvis at the origin)."""
    rng = np.random.default_rng(seed)
    writer = StoreWriter(path, chunk_len=64, overwrite=overwrite, attrs={"synthetic": "blob", "num_keypoints": 5})
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    world_r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # the pelvis frame sits rotated in the world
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
        writer.append_episode({
            "stamp_ns": (t * 1e9).astype(np.int64),
            "img_left": np.stack([blob_image(u, v, image_size, rng) for _ in range(rows)]),
            "img_right": np.stack([blob_image(1 - u, v, image_size, rng) for _ in range(rows)]),
            "q_low": q_low, "kp_pos": pos, "kp_quat": quat, "gripper": width,
        })
    return writer.close()
