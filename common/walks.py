"""Recorded human walks on the G1: TWIST2's example motions, for tests and benchmarks.

A person's motion-capture walks, retargeted to the 29-DoF G1 by TWIST2's authors, kept in
``../shared/third_party/twist2/motions/`` (README there; not part of this repository):
npz files with ``fps``, ``root_pos_m`` (T, 3), ``root_quat_wxyz`` (T, 4) and
``joint_pos`` (T, 29) [rad] in SDK order. :func:`load_walk` returns them as G1
configurations from the first steady frame on (some recordings begin with tilted or
airborne frames).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import AssetError

__all__ = ["WALKS_DIR", "WALK_NAMES", "RecordedWalk", "load_walk"]

_REPO_ROOT = Path(__file__).resolve().parents[1]
#: Relative to the repository root (or the working directory).
WALKS_DIR = "../shared/third_party/twist2/motions"
WALK_NAMES = tuple(f"0807_yanjie_walk_00{i}" for i in range(1, 6))


@dataclass(frozen=True)
class RecordedWalk:
    """One walk as G1 configurations.

    Attributes:
        name: File name without ``.npz``.
        t_s: (T,) sample times from the first steady frame [s].
        q: (T, 36) configurations: root position [m], root quaternion (w, x, y, z), joints [rad].
    """

    name: str
    t_s: np.ndarray
    q: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def load_walk(
    name: str,
    directory: str | Path = WALKS_DIR,
    max_tilt_rad: float = 0.3,
    max_height_dev_m: float = 0.1,
) -> RecordedWalk:
    """Load ``name`` (one of :data:`WALK_NAMES`, or any file of that format in ``directory``).

    Leading frames whose pelvis tilts more than ``max_tilt_rad`` or whose pelvis height
    differs from the recording's median by more than ``max_height_dev_m`` [m] are dropped.

    Raises:
        AssetError: the file is missing or not of this format.
    """
    d = Path(directory)
    if not d.is_dir() and not d.is_absolute():
        d = _REPO_ROOT / d
    path = d / f"{name}.npz"
    if not path.is_file():
        raise AssetError(
            f"walk {path} not found; walks in {d}: "
            f"{', '.join(sorted(p.stem for p in d.glob('*.npz'))) or 'none'}"
        )
    with np.load(path) as f:
        try:
            fps = float(f["fps"])
            pos, quat, joints = (
                np.asarray(f[k], float) for k in ("root_pos_m", "root_quat_wxyz", "joint_pos")
            )
        except KeyError as err:
            raise AssetError(f"{path} lacks {err}: not a walk file") from err
    if pos.shape[1:] != (3,) or quat.shape != (len(pos), 4) or joints.shape != (len(pos), 29):
        raise AssetError(f"{path}: shapes {pos.shape}, {quat.shape}, {joints.shape} do not match")
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    up = 1.0 - 2.0 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)  # cos of the pelvis tilt
    steady = (np.arccos(np.clip(up, -1.0, 1.0)) <= max_tilt_rad) & (
        np.abs(pos[:, 2] - np.median(pos[:, 2])) <= max_height_dev_m
    )
    if not steady.any():
        raise AssetError(f"{path}: no steady frame")
    first = int(np.argmax(steady))
    q = np.concatenate([pos, quat, joints], axis=1)[first:]
    return RecordedWalk(name, np.arange(len(q)) / fps, q)
