"""Training data: mcap recordings -> chunked store -> (observation, action chunk) samples.

Export (``python -m services.policy.dataset rec/*.mcap --out data/store``): each mcap file
is one episode. The left wrist image stamps define the time grid; at each one the nearest
right image is paired (refused beyond ``max_pair_skew_s``), and q_low, the keypoints
(position linear, rotation slerp) and the gripper widths are interpolated to that stamp.
Stamps are the messages' ``stamp_ns`` (latency-corrected by their publishers); a
calibration file, if given, shifts image and gripper stamps by their device latencies
for recordings made without that correction. An episode is kept only when every stream is
there, its keypoints and grippers are valid throughout, and enough frames pair up.

Samples (:class:`PolicyDataset`): observation at row i = the image pair at i and q_low at
rows i-2, i-1, i (clamped to the episode start); action = the keypoints at rows
i+1..i+H (padded with the episode's last row, as Diffusion Policy pads) relative to their
pose at i in the pelvis frame at i (eq. rel_action), plus the absolute widths.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from common.errors import BifrostError, ConfigError, MessageError
from common.geometry import mat_from_quat, quat_normalize, transform
from common.messages import CameraFrame, GripperState, KeypointFrame, LowerBody, decode
from common.topics import GRIPPER, KEYPOINTS, LOWER_BODY, ROBOT_CAMERA, WRIST_CAMERA, topic_for_key
from services.policy.action import ActionLayout, encode_chunk, in_pelvis_frame
from services.policy.config import PolicyConfig
from services.policy.latency import LatencyCalibration
from services.policy.normalizer import Normalizer
from services.policy.store import Store, StoreWriter

__all__ = [
    "ExportConfig",
    "PolicyDataset",
    "decode_image",
    "export_recordings",
    "fit_normalizers",
    "interp_linear",
    "interp_quat",
]


# ---------------------------------------------------------------------------- interpolation


def interp_linear(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Values (len(t), ...) linearly interpolated in time, held constant outside the samples."""
    t_src = np.asarray(t_src, dtype=np.float64)
    v_src = np.asarray(v_src, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    hi = (
        np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1)
        if len(t_src) > 1
        else np.zeros(len(t), int)
    )
    if len(t_src) == 1:
        return np.repeat(v_src[:1], len(t), axis=0)
    lo = hi - 1
    w = np.clip((t - t_src[lo]) / np.maximum(t_src[hi] - t_src[lo], 1e-12), 0.0, 1.0)
    w = w.reshape((-1,) + (1,) * (v_src.ndim - 1))
    return v_src[lo] * (1 - w) + v_src[hi] * w


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.sin(np.where(small, 1.0, theta))
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / s)
    b = np.where(small, w, np.sin(w * theta) / s)
    return quat_normalize(a * q0 + b * q1)


def interp_quat(t_src: np.ndarray, q_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternions (len(t), ..., 4) slerped in time, held outside the samples."""
    t_src, t = np.asarray(t_src, np.float64), np.asarray(t, np.float64)
    q_src = np.asarray(q_src, np.float64)
    if len(t_src) == 1:
        return np.repeat(q_src[:1], len(t), axis=0)
    hi = np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1)
    lo = hi - 1
    w = np.clip((t - t_src[lo]) / np.maximum(t_src[hi] - t_src[lo], 1e-12), 0.0, 1.0)
    w = w.reshape((-1,) + (1,) * (q_src.ndim - 1))
    return _slerp(q_src[lo], q_src[hi], w)


def decode_image(frame: CameraFrame, size: int) -> np.ndarray:
    """RGB uint8 (size, size, 3) of a JPEG/PNG camera frame."""
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(
            f"camera frame {frame.seq} ({frame.side}) does not decode as {frame.encoding}"
        )
    if img.shape[:2] != (size, size):
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------- export


@dataclass(frozen=True)
class ExportConfig:
    """mcap -> store export.

    Attributes:
        recordings: mcap files (one episode each).
        out: Store directory to create.
        camera: ``wrist`` (capture/camera/{side}, collection) or ``robot`` (robot/camera/{side}).
        num_keypoints: Keypoints kept (5: K5; 7: K7, needs K7 recordings).
        image_size: Stored image side [px].
        max_pair_skew_s: Largest left/right stamp difference of a pair [s].
        min_pair_fraction: An episode whose share of paired frames is lower is invalid.
        min_frames: Fewer paired frames make an episode invalid.
        calibration: Latency JSON for recordings whose stamps lack the correction.
        chunk_len: Rows per store chunk.
        overwrite: Replace an existing store at ``out``.
    """

    recordings: tuple[str, ...] = ()
    out: str = "data/policy_store"
    camera: str = "wrist"
    num_keypoints: int = 5
    image_size: int = 224
    max_pair_skew_s: float = 0.02
    min_pair_fraction: float = 0.9
    min_frames: int = 10
    calibration: str | None = None
    chunk_len: int = 64
    overwrite: bool = False


def _read_mcap(path: Path) -> dict[str, list]:
    """Decoded messages by stream name (``camera_left``, ``keypoints``, ...)."""
    from mcap.reader import make_reader

    streams: dict[str, list] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                parts = channel.topic.split("/")
                topic = topic_for_key(parts[1], channel.topic) if len(parts) > 2 else None
                if topic is None:
                    continue
                try:
                    msg = decode(message.data, topic.msg_type)
                except MessageError:
                    streams["_rejected"].append(channel.topic)
                    continue
                name = f"{topic.name}_{msg.side}" if isinstance(msg, CameraFrame) else topic.name
                streams[name].append(msg)
        except Exception as err:  # a truncated file: keep what was readable, say so
            streams["_error"].append(f"{type(err).__name__}: {err}")
    return streams


def _episode_arrays(
    streams: dict[str, list], cfg: ExportConfig, cal: LatencyCalibration
) -> tuple[dict[str, np.ndarray] | None, str]:
    """Time-aligned arrays of one episode, or None and the reason it is not valid."""
    cam = (WRIST_CAMERA if cfg.camera == "wrist" else ROBOT_CAMERA).name
    need = {f"{cam}_left", f"{cam}_right", KEYPOINTS.name, GRIPPER.name, LOWER_BODY.name}
    missing = sorted(n for n in need if not streams.get(n))
    if missing:
        return None, f"missing streams: {', '.join(missing)}"
    left = sorted(streams[f"{cam}_left"], key=lambda m: m.stamp_ns)
    right = sorted(streams[f"{cam}_right"], key=lambda m: m.stamp_ns)
    kps: list[KeypointFrame] = sorted(streams[KEYPOINTS.name], key=lambda m: m.stamp_ns)
    grips: list[GripperState] = sorted(streams[GRIPPER.name], key=lambda m: m.stamp_ns)
    lows: list[LowerBody] = sorted(streams[LOWER_BODY.name], key=lambda m: m.stamp_ns)
    k = cfg.num_keypoints
    if len(kps[0].pos_m) < k:
        return None, f"recording has {len(kps[0].pos_m)} keypoints, {k} requested"
    if not all(np.all(m.valid[:k]) for m in kps):
        return None, "keypoint tracking lost (invalid keypoint frames)"
    if not all(np.all(m.valid) for m in grips):
        return None, "gripper driver silent (invalid gripper frames)"
    cam_shift = int(cal.camera_s * 1e9)
    t_left = np.array([m.stamp_ns for m in left], np.int64) - cam_shift
    t_right = np.array([m.stamp_ns for m in right], np.int64) - cam_shift
    t_kp = np.array([m.stamp_ns for m in kps], np.int64)
    t_grip = np.array([m.stamp_ns for m in grips], np.int64) - int(cal.gripper_s * 1e9)
    t_low = np.array([m.stamp_ns for m in lows], np.int64)
    start = max(t_kp[0], t_grip[0], t_low[0], t_right[0])
    stop = min(t_kp[-1], t_grip[-1], t_low[-1], t_right[-1])
    inside = np.flatnonzero((t_left >= start) & (t_left <= stop))
    if len(inside) == 0:
        return None, "streams do not overlap in time"
    j = np.clip(np.searchsorted(t_right, t_left[inside]), 1, len(t_right) - 1)
    j = np.where(
        np.abs(t_right[j - 1] - t_left[inside]) <= np.abs(t_right[j] - t_left[inside]), j - 1, j
    )
    paired = np.abs(t_right[j] - t_left[inside]) <= cfg.max_pair_skew_s * 1e9
    if paired.mean() < cfg.min_pair_fraction or paired.sum() < cfg.min_frames:
        return (
            None,
            (
                f"only {paired.sum()} of {len(inside)} image pairs within"
                f" {cfg.max_pair_skew_s * 1e3:.0f} ms"
            ),
        )
    rows, rj = inside[paired], j[paired]
    t = t_left[rows]
    origin = t[0]
    ts = lambda a: (a - origin) * 1e-9  # noqa: E731 (seconds relative to the episode start)
    out = {
        "stamp_ns": t,
        "img_left": np.stack([decode_image(left[i], cfg.image_size) for i in rows]),
        "img_right": np.stack([decode_image(right[i], cfg.image_size) for i in rj]),
        "q_low": interp_linear(ts(t_low), np.stack([m.joint_pos for m in lows]), ts(t)),
        "kp_pos": interp_linear(ts(t_kp), np.stack([m.pos_m[:k] for m in kps]), ts(t)),
        "kp_quat": interp_quat(ts(t_kp), np.stack([m.quat[:k] for m in kps]), ts(t)),
        "gripper": interp_linear(ts(t_grip), np.stack([m.width_m for m in grips]), ts(t)),
    }
    return out, ""


def export_recordings(cfg: ExportConfig, progress: bool = True) -> dict:
    """Export the valid episodes of ``cfg.recordings`` into a store; returns a report."""
    if cfg.camera not in ("wrist", "robot"):
        raise ConfigError(f"camera {cfg.camera!r} is not valid; valid cameras: wrist, robot")
    cal = LatencyCalibration.load(cfg.calibration) if cfg.calibration else LatencyCalibration()
    report = {"kept": [], "skipped": {}}
    attrs = {
        "num_keypoints": cfg.num_keypoints,
        "image_size": cfg.image_size,
        "camera": cfg.camera,
        "calibration": cal.to_dict(),
    }
    writer = StoreWriter(cfg.out, cfg.chunk_len, overwrite=cfg.overwrite, attrs=attrs)
    for path in tqdm(cfg.recordings, desc="export", unit="episode", disable=not progress):
        streams = _read_mcap(Path(path))
        arrays, reason = _episode_arrays(streams, cfg, cal)
        if arrays is None:
            report["skipped"][str(path)] = reason
            continue
        writer.append_episode(arrays)
        report["kept"].append(str(path))
    writer.close()
    report["rows"] = writer.rows
    (Path(cfg.out) / "export_report.json").write_text(json.dumps(report, indent=1))
    return report


# ---------------------------------------------------------------------------- samples


class PolicyDataset(torch.utils.data.Dataset):
    """(images, q_low history, action chunk) samples of a store.

    Args:
        store: The store (or its path).
        cfg: Policy config (keypoint count, horizon, history length).
        episodes: Episode indices to draw from (all by default).
    """

    def __init__(
        self, store: Store | str | Path, cfg: PolicyConfig, episodes: Sequence[int] | None = None
    ):
        self.store = store if isinstance(store, Store) else Store(store)
        self.cfg = cfg
        self.layout = ActionLayout(cfg.num_keypoints, cfg.horizon)
        k_store = self.store.arrays["kp_pos"][1][0]
        if k_store < cfg.num_keypoints:
            raise ConfigError(
                f"store holds {k_store} keypoints, the policy wants {cfg.num_keypoints}"
            )
        n_ep = len(self.store.episode_ends)
        self.episodes = list(range(n_ep)) if episodes is None else list(episodes)
        starts, ends = self.store.episode_starts, self.store.episode_ends
        self._rows = (
            np.concatenate([np.arange(starts[e], ends[e]) for e in self.episodes])
            if self.episodes
            else np.zeros(0, np.int64)
        )
        ep_of_row = np.searchsorted(ends, np.arange(len(self.store)), side="right")
        self._start, self._end = starts[ep_of_row], ends[ep_of_row]
        k = cfg.num_keypoints
        pos, quat = self.store.all("kp_pos")[:, :k], self.store.all("kp_quat")[:, :k]
        self._poses = transform(pos, mat_from_quat(quat))
        self._q_low = self.store.all("q_low").astype(np.float32)
        self._gripper = self.store.all("gripper")
        self._actions = (
            np.stack([self._action(int(r)) for r in self._rows]).astype(np.float32)
            if len(self._rows)
            else np.zeros((0, cfg.horizon, self.layout.dim), np.float32)
        )

    def _action(self, row: int) -> np.ndarray:
        fut = np.minimum(np.arange(row + 1, row + 1 + self.cfg.horizon), self._end[row] - 1)
        pelvis = self._poses[row, 0]
        query = in_pelvis_frame(self._poses[row], pelvis)
        future = in_pelvis_frame(self._poses[fut], pelvis)
        return encode_chunk(query, future, self._gripper[fut])

    def history_rows(self, row: int) -> np.ndarray:
        return np.maximum(np.arange(row - self.cfg.q_low_history + 1, row + 1), self._start[row])

    @property
    def actions(self) -> np.ndarray:
        return self._actions

    def q_low_rows(self) -> np.ndarray:
        return self._q_low[self._rows]

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        row = int(self._rows[i])
        images = np.stack([self.store.get("img_left", row), self.store.get("img_right", row)])
        return {
            "images": torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))),
            "q_low": torch.from_numpy(self._q_low[self.history_rows(row)]),
            "action": torch.from_numpy(self._actions[i]),
        }


def fit_normalizers(dataset: PolicyDataset) -> tuple[Normalizer, Normalizer]:
    """Action normalizer (translations and widths to [-1, 1], rotations unscaled) and q_low's."""
    return (
        Normalizer.fit(dataset.actions, dataset.layout.scaled_mask, pin_narrow=True),
        Normalizer.fit(dataset.q_low_rows()),
    )


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train and validation episode indices (at least one each when there are two or more)."""
    order = np.random.default_rng(seed).permutation(n_episodes).tolist()
    n_val = int(round(n_episodes * val_fraction))
    n_val = min(max(n_val, 1 if n_episodes > 1 and val_fraction > 0 else 0), n_episodes - 1)
    return sorted(order[n_val:]), sorted(order[:n_val])


def main(argv: Sequence[str] | None = None) -> None:
    import tyro

    cfg = tyro.cli(ExportConfig, args=argv)
    try:
        report = export_recordings(cfg)
    except BifrostError as err:
        raise SystemExit(f"error: {err}") from None
    for path, reason in report["skipped"].items():
        print(f"skipped {path}: {reason}")
    print(
        json.dumps(
            {
                "kept": len(report["kept"]),
                "skipped": len(report["skipped"]),
                "rows": report["rows"],
                "out": cfg.out,
            }
        )
    )


if __name__ == "__main__":
    main()
