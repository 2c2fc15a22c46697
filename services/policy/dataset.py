"""Training data: mcap recordings -> chunked store -> (observation, action chunk) samples.

Export (``python -m services.policy.dataset rec/*.mcap --out data/store``): each mcap file
is one episode. Rows lie on a fixed grid t_i = t_0 + i·``step_dt_s`` over the span every
stream covers (the builder checks the spacing it produced, to 1 ns of rounding). At each
row:

- the keypoints are the **robot keypoint frames SKR tracks**: the forward kinematics of
  each recorded SKR :class:`~common.messages.Reference` (root pose and 29 joints, the
  calibrated offsets, leg scaling and alignment already applied by SKR), positions
  interpolated linearly and rotations by slerp to t_i. Deployment decodes the policy's
  chunk (:func:`services.policy.action.decode_chunk`) against the keypoint FK of the
  reference the controller tracked at the observation time
  (:class:`services.policy.service.PolicyService`), so the frames the actions are
  expressed in are the frames they are decoded in;
- q_low (the retargeter's 15 lower-body joints) and the gripper widths are interpolated
  linearly;
- each wrist image is the frame of that side nearest to t_i; a row whose nearest left or
  right frame is more than half a step away keeps its keypoints (later rows' action
  chunks need them) but is dropped as an observation (``image_ok`` False) and counted.

Stamps are the messages' ``stamp_ns`` (latency-corrected by their publishers); a
calibration file, if given, shifts image and gripper stamps by their device latencies
for recordings made without that correction.

An episode is left out, and listed with its reason in ``export_report.json``, when the
recorder's validity report rejects it (``python -m services.recorder.validity``, run as a
tool: tracking gaps, keypoint jumps, SKR residuals, joint limits, foot sliding), when the
scripted demonstrator's task predicate failed (``demo_success`` false in the episode's
``bifrost.episode_end`` metadata, written by the ``source:task`` capture), when a stream
is missing or holds a hole longer than ``max_gap_s``, when a gripper driver was silent,
when too many image rows are dropped, or when the file is truncated.

Samples (:class:`PolicyDataset`): at each row i whose images are there, observation =
the image pair at i and q_low at rows i-2, i-1, i (clamped to the episode start); action
= the keypoints at rows i+1..i+H (padded with the episode's last row, as Diffusion Policy
pads) relative to their pose at i in the pelvis frame at i (eq. rel_action; the pelvis's
rotation in the heading frame at i, :mod:`services.policy.action`), plus the absolute
widths.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from common.errors import BifrostError, ConfigError, MessageError
from common.g1 import layout
from common.geometry import interp_linear, interp_quat, mat_from_quat, quat_from_mat, transform
from common.kinematics import G1Kinematics
from common.messages import CameraFrame, GripperState, LowerBody, Reference, decode
from common.topics import (
    GRIPPER,
    LOWER_BODY,
    REFERENCE,
    ROBOT_CAMERA,
    WRIST_CAMERA,
    topic_for_key,
)
from services.policy.action import ActionLayout, encode_chunk, in_pelvis_frame
from services.policy.config import PolicyConfig
from services.policy.latency import LatencyCalibration
from services.policy.normalizer import Normalizer
from services.policy.store import Store, StoreWriter

__all__ = [
    "ExportConfig",
    "GridError",
    "PolicyDataset",
    "decode_image",
    "export_recordings",
    "fit_normalizers",
    "step_grid_ns",
]


class GridError(BifrostError):
    """The rows an export produced are not on the fixed step grid (a builder bug)."""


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
        step_dt_s: Row spacing [s]; the policy's ``step_dt_s`` (training checks they agree).
        max_gap_s: A stream (references, q_low, grippers) with a longer hole between two
            messages makes its episode invalid: interpolating across it would invent data [s].
        max_dropped_fraction: An episode that drops a larger share of its image rows is invalid.
        min_rows: An episode with fewer rows that keep their images is invalid.
        validity: Run the recorder's validity report on the recordings and leave out the
            episodes it rejects.
        validity_bounds: Bounds of the validity report to replace, by their
            ``ValidityConfig`` name (``--validity-bounds max_limit_fraction 0.5``).
        calibration: Latency JSON for recordings whose stamps lack the correction.
        chunk_len: Rows per store chunk.
        overwrite: Replace an existing store at ``out``.
        lerobot: Also write the kept episodes as a LeRobotDataset v3.0 folder here
            (:mod:`services.policy.lerobot`); None: the store only.
    """

    recordings: tuple[str, ...] = ()
    out: str = "data/policy_store"
    camera: str = "wrist"
    num_keypoints: int = 5
    image_size: int = 224
    step_dt_s: float = 1.0 / 30.0
    max_gap_s: float = 0.3
    max_dropped_fraction: float = 0.1
    min_rows: int = 10
    validity: bool = True
    validity_bounds: dict[str, float] = field(default_factory=dict)
    calibration: str | None = None
    chunk_len: int = 64
    overwrite: bool = False
    lerobot: str | None = None


def step_grid_ns(start_ns: int, stop_ns: int, step_dt_s: float) -> np.ndarray:
    """Stamps [ns] t_0 + i·step_dt_s (rounded to the ns) from ``start_ns`` up to ``stop_ns``.

    Raises:
        GridError: a spacing differs from ``step_dt_s`` by more than the 1 ns rounding.
    """
    n = (
        int(np.floor((stop_ns - start_ns) * 1e-9 / step_dt_s + 1e-9)) + 1
        if stop_ns >= start_ns
        else 0
    )
    grid = start_ns + np.round(np.arange(n) * step_dt_s * 1e9).astype(np.int64)
    spacing = np.diff(grid) - step_dt_s * 1e9
    if len(spacing) and np.abs(spacing).max() > 1.0:
        raise GridError(
            f"row spacing off the {step_dt_s * 1e3:.3f} ms grid by up to"
            f" {np.abs(spacing).max():.0f} ns"
        )
    return grid


def _read_mcap(path: Path) -> tuple[dict[str, list], dict[str, dict[str, str]]]:
    """Decoded messages by stream name (``wrist_camera_left``, ``reference``, ...; the
    reading error of a truncated file under ``_error``) and the file's metadata records by
    name (``bifrost.episode``, ``bifrost.episode_end``)."""
    from mcap.reader import make_reader

    streams: dict[str, list] = defaultdict(list)
    metadata: dict[str, dict[str, str]] = {}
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
            fh.seek(0)
            for record in make_reader(fh).iter_metadata():
                metadata[record.name] = dict(record.metadata)
        except Exception as err:  # a truncated file: say so (the episode is left out)
            streams["_error"].append(f"{type(err).__name__}: {err}")
    return streams, metadata


def _stamps(msgs: list, shift_s: float = 0.0) -> np.ndarray:
    return np.array([m.stamp_ns for m in msgs], np.int64) - int(round(shift_s * 1e9))


def _nearest(t_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into sorted ``t_src`` of the stamp nearest to each of ``t``."""
    if len(t_src) == 1:
        return np.zeros(len(t), np.int64)
    j = np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1)
    return np.where(np.abs(t_src[j - 1] - t) <= np.abs(t_src[j] - t), j - 1, j)


def _episode_arrays(
    streams: dict[str, list],
    meta: dict[str, dict[str, str]],
    cfg: ExportConfig,
    cal: LatencyCalibration,
    kin: G1Kinematics,
) -> tuple[dict[str, np.ndarray] | None, str]:
    """Grid-aligned arrays of one episode, or None and the reason it is left out."""
    if streams.get("_error"):
        return None, f"unreadable recording: {streams['_error'][0]}"
    success = meta.get("bifrost.episode_end", {}).get("demo_success", "")
    if success == "false":
        return None, "the demonstrator's task predicate failed (demo_success false)"
    recorded_k = meta.get("bifrost.episode", {}).get("layout", "")
    if recorded_k == "K5" and cfg.num_keypoints == 7:
        return None, "recording has a K5 layout, K7 requested"
    cam = (WRIST_CAMERA if cfg.camera == "wrist" else ROBOT_CAMERA).name
    need = {f"{cam}_left", f"{cam}_right", REFERENCE.name, GRIPPER.name, LOWER_BODY.name}
    missing = sorted(n for n in need if not streams.get(n))
    if missing:
        return None, f"missing streams: {', '.join(missing)}"
    by_stamp = lambda name: sorted(streams[name], key=lambda m: m.stamp_ns)  # noqa: E731
    left, right = by_stamp(f"{cam}_left"), by_stamp(f"{cam}_right")
    refs: list[Reference] = by_stamp(REFERENCE.name)
    grips: list[GripperState] = by_stamp(GRIPPER.name)
    lows: list[LowerBody] = by_stamp(LOWER_BODY.name)
    if not all(np.all(m.valid) for m in grips):
        return None, "gripper driver silent (invalid gripper frames)"
    t_left, t_right = _stamps(left, cal.camera_s), _stamps(right, cal.camera_s)
    t_ref, t_grip, t_low = _stamps(refs), _stamps(grips, cal.gripper_s), _stamps(lows)
    for name, t in (("reference", t_ref), ("gripper", t_grip), ("q_low", t_low)):
        gap_s = float(np.diff(t).max()) * 1e-9 if len(t) > 1 else 0.0
        if gap_s > cfg.max_gap_s:
            return None, f"{name} stream has a {gap_s:.2f} s hole (max_gap_s {cfg.max_gap_s} s)"
    start = max(t[0] for t in (t_ref, t_grip, t_low, t_left, t_right))
    stop = min(t[-1] for t in (t_ref, t_grip, t_low, t_left, t_right))
    grid = step_grid_ns(int(start), int(stop), cfg.step_dt_s)
    if len(grid) == 0:
        return None, "streams do not overlap in time"
    half_ns = 0.5 * cfg.step_dt_s * 1e9
    i_left, i_right = _nearest(t_left, grid), _nearest(t_right, grid)
    image_ok = (np.abs(t_left[i_left] - grid) <= half_ns) & (
        np.abs(t_right[i_right] - grid) <= half_ns
    )
    dropped = int((~image_ok).sum())
    if dropped > cfg.max_dropped_fraction * len(grid) or image_ok.sum() < cfg.min_rows:
        return None, (
            f"{dropped} of {len(grid)} image rows have no frame within half a step"
            f" ({half_ns * 1e-6:.1f} ms); {int(image_ok.sum())} rows left (min_rows {cfg.min_rows})"
        )
    kps = layout(cfg.num_keypoints)
    fk = np.stack(
        [
            kin.keypoint_poses(kin.configuration(m.joint_pos, m.root_pos_m, m.root_quat), kps)
            for m in refs
        ]
    )
    ts = lambda a: (a - grid[0]) * 1e-9  # noqa: E731 (seconds from the first row)
    decoded: dict[tuple[str, int], np.ndarray] = {}

    def image(frames: list[CameraFrame], side: str, i: int) -> np.ndarray:
        if (side, i) not in decoded:
            decoded[side, i] = decode_image(frames[i], cfg.image_size)
        return decoded[side, i]

    out = {
        "stamp_ns": grid,
        "image_ok": image_ok,
        "img_left": np.stack([image(left, "left", int(i)) for i in i_left]),
        "img_right": np.stack([image(right, "right", int(i)) for i in i_right]),
        "q_low": interp_linear(ts(t_low), np.stack([m.joint_pos for m in lows]), ts(grid)),
        "kp_pos": interp_linear(ts(t_ref), fk[:, :, :3, 3], ts(grid)),
        "kp_quat": interp_quat(ts(t_ref), quat_from_mat(fk[:, :, :3, :3]), ts(grid)),
        "gripper": interp_linear(ts(t_grip), np.stack([m.width_m for m in grips]), ts(grid)),
    }
    return out, ""


def _validity(recordings: Sequence[str], bounds: dict[str, float]) -> dict[str, list[str]]:
    """Reasons the recorder's validity report gives per file (empty list: valid).

    Run as the recorder's own tool (``python -m services.recorder.validity --json``): one
    service does not import another's modules.
    """
    args = [
        a for name, value in bounds.items() for a in (f"--{name.replace('_', '-')}", str(value))
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "services.recorder.validity", *recordings, *args, "--json"],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    if proc.returncode not in (0, 1):
        raise ConfigError(f"the validity report failed: {proc.stderr.strip()[-500:]}")
    reasons: dict[str, list[str]] = {}
    for episode in json.loads(proc.stdout)["episodes"]:
        for f in episode["files"]:
            reasons[str(Path(f).resolve())] = list(episode["reasons"])
    return reasons


def export_recordings(cfg: ExportConfig, progress: bool = True) -> dict:
    """Export the valid episodes of ``cfg.recordings`` into a store; returns a report.

    The report (also ``out/export_report.json``): ``kept`` (paths), ``skipped`` (path ->
    reason), ``episodes`` (per kept episode: path, rows, dropped image rows, task, seed),
    ``rows`` and ``dropped_image_rows`` in total.
    """
    if cfg.camera not in ("wrist", "robot"):
        raise ConfigError(f"camera {cfg.camera!r} is not valid; valid cameras: wrist, robot")
    layout(cfg.num_keypoints)  # raises with the valid layouts
    if cfg.step_dt_s <= 0:
        raise ConfigError(f"step_dt_s must be positive, got {cfg.step_dt_s}")
    cal = LatencyCalibration.load(cfg.calibration) if cfg.calibration else LatencyCalibration()
    missing = [p for p in cfg.recordings if not Path(p).is_file()]
    if missing:
        raise ConfigError(f"no such recording(s): {', '.join(missing)}")
    invalid = (
        _validity(cfg.recordings, cfg.validity_bounds) if cfg.validity and cfg.recordings else {}
    )
    report: dict = {"kept": [], "skipped": {}, "episodes": []}
    writer = StoreWriter(
        cfg.out,
        cfg.chunk_len,
        overwrite=cfg.overwrite,
        attrs={
            "num_keypoints": cfg.num_keypoints,
            "image_size": cfg.image_size,
            "camera": cfg.camera,
            "step_dt_s": cfg.step_dt_s,
            "keypoint_frames": "robot",
            "calibration": cal.to_dict(),
        },
    )
    kin = G1Kinematics()
    for path in tqdm(cfg.recordings, desc="export", unit="episode", disable=not progress):
        reasons = invalid.get(str(Path(path).resolve()), [])
        if reasons:
            report["skipped"][str(path)] = "validity report: " + "; ".join(reasons)
            continue
        streams, meta = _read_mcap(Path(path))
        arrays, reason = _episode_arrays(streams, meta, cfg, cal, kin)
        if arrays is None:
            report["skipped"][str(path)] = reason
            continue
        writer.append_episode(arrays)
        episode = meta.get("bifrost.episode", {})
        report["kept"].append(str(path))
        report["episodes"].append(
            {
                "path": str(path),
                "rows": len(arrays["stamp_ns"]),
                "dropped_image_rows": int((~arrays["image_ok"]).sum()),
                "task": episode.get("task", ""),
                "seed": episode.get("seed", ""),
            }
        )
    writer.attrs["episodes"] = report["episodes"]
    writer.close()
    report["rows"] = writer.rows
    report["dropped_image_rows"] = sum(e["dropped_image_rows"] for e in report["episodes"])
    (Path(cfg.out) / "export_report.json").write_text(json.dumps(report, indent=1))
    if cfg.lerobot is not None and report["kept"]:
        from services.policy.lerobot import export_lerobot

        report["lerobot"] = str(
            export_lerobot(Store(cfg.out), cfg.lerobot, overwrite=cfg.overwrite)
        )
    return report


# ---------------------------------------------------------------------------- samples


class PolicyDataset(torch.utils.data.Dataset):
    """(images, q_low history, action chunk) samples of a store, one per row with images.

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
        if not len(self.store.episode_ends):
            raise ConfigError(
                f"store {self.store.path} holds no episode: its export kept none"
                f" ({self.store.path / 'export_report.json'} says why each was skipped)"
            )
        k_store = self.store.arrays["kp_pos"][1][0]
        if k_store < cfg.num_keypoints:
            raise ConfigError(
                f"store holds {k_store} keypoints, the policy wants {cfg.num_keypoints}"
            )
        store_dt_s = self.store.attrs.get("step_dt_s")
        if store_dt_s is None or abs(store_dt_s - cfg.step_dt_s) > 1e-9:
            raise ConfigError(
                f"store rows are {store_dt_s} s apart, the policy's step_dt_s is"
                f" {cfg.step_dt_s} s; export with --step-dt-s {cfg.step_dt_s}"
            )
        store_size = self.store.arrays["img_left"][1][0]
        if store_size != cfg.image_size:
            raise ConfigError(
                f"store images are {store_size} px, the policy's image_size is"
                f" {cfg.image_size} px; export with --image-size {cfg.image_size}"
            )
        n_ep = len(self.store.episode_ends)
        self.episodes = list(range(n_ep)) if episodes is None else list(episodes)
        starts, ends = self.store.episode_starts, self.store.episode_ends
        image_ok = self.store.all("image_ok")
        self._rows = (
            np.concatenate([np.arange(starts[e], ends[e]) for e in self.episodes])
            if self.episodes
            else np.zeros(0, np.int64)
        )
        self._rows = self._rows[image_ok[self._rows]]  # rows without their images are no sample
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

    def _future_rows(self, rows):
        """(..., H) the rows of the chunk steps after each of ``rows`` (padded with the
        episode's last row)."""
        rows = np.asarray(rows)
        steps = rows[..., None] + np.arange(1, self.cfg.horizon + 1)
        return np.minimum(steps, self._end[rows][..., None] - 1)

    def _action(self, row: int) -> np.ndarray:
        fut = self._future_rows(row)
        pelvis = self._poses[row, 0]
        query = in_pelvis_frame(self._poses[row], pelvis)
        future = in_pelvis_frame(self._poses[fut], pelvis)
        return encode_chunk(
            query, future, self._gripper[fut], pelvis[:3, :3], self.cfg.action_frame
        )

    def history_rows(self, row: int) -> np.ndarray:
        return np.maximum(np.arange(row - self.cfg.q_low_history + 1, row + 1), self._start[row])

    @property
    def actions(self) -> np.ndarray:
        return self._actions

    def q_low_rows(self) -> np.ndarray:
        return self._q_low[self._rows]

    def keypoint_box(self, block: int = 1024) -> np.ndarray:
        """(K, 2, 3) the lowest and highest position [m] of each keypoint over every sample's
        chunk steps, in the sample's query-time pelvis frame: where the demonstrations put
        each keypoint (:class:`services.policy.service.PolicyService` keeps a policy's
        targets within it)."""
        k = self.cfg.num_keypoints
        lo, hi = np.full((k, 3), np.inf), np.full((k, 3), -np.inf)
        for start in range(0, len(self._rows), block):
            rows = self._rows[start : start + block]
            pelvis = self._poses[rows, 0][:, None]  # (B, 1, 4, 4)
            pos = in_pelvis_frame(self._poses[self._future_rows(rows)], pelvis)[..., :3, 3]
            lo = np.minimum(lo, pos.min(axis=(0, 1)))
            hi = np.maximum(hi, pos.max(axis=(0, 1)))
        return np.stack([lo, hi], axis=1)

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
    """Action normalizer (every dim to [-1, 1], the 6-D rotation components included; a
    dim the data holds constant pinned there) and q_low's (each joint's range widened to
    at least ``q_low_min_span_rad``, :meth:`~services.policy.normalizer.Normalizer.fit`).

    The sampler clips its normalized chunks to [-1, 1], so every predicted component stays
    within the range the data holds. That bounds the rotations too: a keypoint that never
    turns relative to its query pose in the data (the feet of a standing task) is not
    turned by the network's error, which each chunk's decode against the tracked
    reference would otherwise accumulate from chunk to chunk; the pelvis's tilt, absolute
    (:mod:`services.policy.action`), stays within the tilts the demonstrations held. Any
    6-D vector decodes to a valid rotation (Gram–Schmidt,
    :func:`~services.policy.action.decode_chunk`).
    """
    return (
        Normalizer.fit(dataset.actions, pin_narrow=True),
        Normalizer.fit(dataset.q_low_rows(), min_span=dataset.cfg.q_low_min_span_rad),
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
                "dropped_image_rows": report["dropped_image_rows"],
                "out": cfg.out,
                "lerobot": report.get("lerobot"),
            }
        )
    )


if __name__ == "__main__":
    main()
