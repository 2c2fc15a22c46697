"""A store's episodes as a LeRobotDataset v3.0 folder (the format robot-learning users share).

Layout written (codebase_version ``v3.0``, every episode in one file of each kind)::

    meta/info.json                              fps, features, path templates, totals
    meta/stats.json                             per feature: min, max, mean, std, count
    meta/tasks.parquet                          task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet    per episode: length, tasks, row and video
                                                ranges, per-episode stats
    data/chunk-000/file-000.parquet             one row per frame
    videos/observation.images.<side>_wrist/chunk-000/file-000.mp4

Frames are the store's rows (the fixed ``step_dt_s`` grid, so ``fps`` = 1 / step_dt_s must
be an integer). Features per frame:

- ``observation.images.left_wrist`` / ``right_wrist``: the wrist images (video, MPEG-4
  Part 2 via OpenCV's FFmpeg, yuv420p); a row whose images were dropped holds the
  nearest frame and ``observation.image_ok`` False;
- ``observation.state``: q_low, the 15 lower-body joints [rad];
- ``action``: the robot keypoint poses of the row (the frames SKR tracks, world frame):
  per keypoint x, y, z [m] then the quaternion w, x, y, z; then the two gripper widths
  [m]. A learner forms chunks with ``delta_timestamps``; bifrost's relative chunk
  (eq. rel_action) is computed from these poses;
- ``timestamp`` [s] from the episode start, ``frame_index``, ``episode_index``, ``index``,
  ``task_index``.

Video stats are per channel over a frame sample, scaled to [0, 1], shape (3, 1, 1), as
LeRobot computes them.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from common.errors import ConfigError
from common.g1 import JOINT_NAMES, LOWER_BODY_INDICES, layout
from services.policy.store import Store

__all__ = ["CODEBASE_VERSION", "export_lerobot"]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_KEYS = {
    "img_left": "observation.images.left_wrist",
    "img_right": "observation.images.right_wrist",
}
STATS = ("min", "max", "mean", "std", "count")


def _stats(x: np.ndarray) -> dict[str, list]:
    x = np.asarray(x, np.float64)
    return {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(len(x))],
    }


def _image_stats(frames: np.ndarray, max_frames: int = 200) -> dict[str, list]:
    """Per-channel stats (3, 1, 1) of uint8 RGB frames (N, H, W, 3), scaled to [0, 1]."""
    idx = np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int)
    x = frames[idx].astype(np.float64) / 255.0
    per = lambda a: a.reshape(3, 1, 1).tolist()  # noqa: E731
    return {
        "min": per(x.min(axis=(0, 1, 2))),
        "max": per(x.max(axis=(0, 1, 2))),
        "mean": per(x.mean(axis=(0, 1, 2))),
        "std": per(x.std(axis=(0, 1, 2))),
        "count": [int(len(frames))],
    }


def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise ConfigError(f"OpenCV cannot write an MPEG-4 video at {path}")
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


def _vector(x: np.ndarray, dtype: pa.DataType) -> pa.Array:
    x = np.ascontiguousarray(x)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), dtype), x.shape[1])


def export_lerobot(store: Store, out: str | Path, overwrite: bool = False) -> Path:
    """Write ``store``'s episodes to ``out`` as a LeRobotDataset v3.0; returns ``out``.

    Raises:
        ConfigError: ``out`` exists (without ``overwrite``), the store has no episode, or
            its step is not a whole number of frames per second.
    """
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise ConfigError(f"{out} exists; pass overwrite or choose another folder")
        shutil.rmtree(out)
    step_dt_s = float(store.attrs["step_dt_s"])
    fps = round(1.0 / step_dt_s)
    if abs(fps * step_dt_s - 1.0) > 1e-6:
        raise ConfigError(f"step_dt_s {step_dt_s} s is not a whole number of frames per second")
    if not len(store.episode_ends):
        raise ConfigError("the store holds no episode; nothing to export")
    kps = layout(int(store.attrs["num_keypoints"]))
    episodes = store.attrs.get("episodes") or [{} for _ in store.episode_ends]
    tasks = sorted({e.get("task") or "unnamed" for e in episodes})
    task_index = {t: i for i, t in enumerate(tasks)}
    n = len(store)
    starts, ends = store.episode_starts, store.episode_ends
    ep_of_row = np.searchsorted(ends, np.arange(n), side="right")
    frame_index = np.arange(n) - starts[ep_of_row]
    ep_task = np.array([task_index[e.get("task") or "unnamed"] for e in episodes])
    k = len(kps)
    action = np.concatenate(
        [
            np.concatenate(
                [store.all("kp_pos")[:, :k], store.all("kp_quat")[:, :k]], axis=-1
            ).reshape(n, k * 7),
            store.all("gripper"),
        ],
        axis=1,
    ).astype(np.float32)
    state = store.all("q_low").astype(np.float32)
    image_ok = store.all("image_ok").astype(bool)
    columns = {
        "observation.state": state,
        "observation.image_ok": image_ok[:, None],
        "action": action,
        "timestamp": (frame_index * step_dt_s).astype(np.float32)[:, None],
        "frame_index": frame_index.astype(np.int64)[:, None],
        "episode_index": ep_of_row.astype(np.int64)[:, None],
        "index": np.arange(n, dtype=np.int64)[:, None],
        "task_index": ep_task[ep_of_row].astype(np.int64)[:, None],
    }
    names = {
        "observation.state": [JOINT_NAMES[i] for i in LOWER_BODY_INDICES],
        "action": [f"{kp.value}.{c}" for kp in kps for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        + ["left_gripper.width_m", "right_gripper.width_m"],
    }
    features: dict[str, dict] = {}
    for key, x in columns.items():
        dtype = "bool" if x.dtype == bool else str(x.dtype)
        features[key] = {"dtype": dtype, "shape": [x.shape[1]], "names": names.get(key)}
    table = pa.table(
        {
            key: _vector(x, pa.from_numpy_dtype(x.dtype)) if x.shape[1] > 1 else pa.array(x[:, 0])
            for key, x in columns.items()
        }
    )
    data_path = out / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, data_path)

    stats = {key: _stats(x) for key, x in columns.items() if key != "observation.image_ok"}
    stats["observation.image_ok"] = _stats(image_ok[:, None].astype(np.float64))
    size = int(store.attrs["image_size"])
    for name, key in VIDEO_KEYS.items():
        frames = store.all(name)
        _write_video(
            out / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0), frames, fps
        )
        stats[key] = _image_stats(frames)
        features[key] = {
            "dtype": "video",
            "shape": [size, size, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": size,
                "video.width": size,
                "video.codec": "mpeg4",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }

    ep_cols: dict[str, list] = {
        "episode_index": list(range(len(ends))),
        "tasks": [[tasks[ep_task[e]]] for e in range(len(ends))],
        "length": [int(ends[e] - starts[e]) for e in range(len(ends))],
        "data/chunk_index": [0] * len(ends),
        "data/file_index": [0] * len(ends),
        "dataset_from_index": [int(s) for s in starts],
        "dataset_to_index": [int(e) for e in ends],
        "meta/episodes/chunk_index": [0] * len(ends),
        "meta/episodes/file_index": [0] * len(ends),
    }
    for key in VIDEO_KEYS.values():
        ep_cols[f"videos/{key}/chunk_index"] = [0] * len(ends)
        ep_cols[f"videos/{key}/file_index"] = [0] * len(ends)
        ep_cols[f"videos/{key}/from_timestamp"] = [float(s) / fps for s in starts]
        ep_cols[f"videos/{key}/to_timestamp"] = [float(e) / fps for e in ends]
    for key, x in columns.items():
        per_ep = [_stats(x[s:e].astype(np.float64)) for s, e in zip(starts, ends, strict=True)]
        for stat in STATS:
            ep_cols[f"stats/{key}/{stat}"] = [st[stat] for st in per_ep]
    episodes_path = out / EPISODES_PATH
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_cols), episodes_path)

    # pandas metadata makes "task" the DataFrame index, as LeRobot's tasks.parquet has it.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    task_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    task_table = task_table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(task_table, out / "meta/tasks.parquet")

    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "unitree_g1",
        "total_episodes": len(ends),
        "total_frames": n,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(ends)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }
    (out / "meta/info.json").write_text(json.dumps(info, indent=4))
    (out / "meta/stats.json").write_text(json.dumps(stats, indent=4))
    return out
