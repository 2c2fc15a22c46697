"""SKR offline over a keypoint stream: the references the retarget service would publish.

The frames are retargeted one by one with warm start, as the service does in collection
mode, and the solves are resampled onto any time (root and joints linearly, the root
quaternion by slerp: :func:`~services.retarget.resample.interpolate_references`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.messages import KeypointFrame, Reference
from services.retarget.resample import interpolate_references
from services.retarget.skr import SkrConfig, SkrRetargeter

__all__ = ["SkrTrack"]


class SkrTrack:
    """A keypoint stream through SKR, as a reference at any time of the stream.

    Args:
        frames: The keypoint frames in stamp order; t = 0 is the first frame's stamp.
        skr: SKR settings (default: :class:`~services.retarget.skr.SkrConfig` for the
            frames' layout).

    Attributes:
        t_s: (N,) time of each frame since the first [s].
        q: (N, 36) the solves [root_pos m, root_quat wxyz, joints rad].
        ok: (N,) each solve met SKR's acceptance bounds.
        duration_s: Time of the last frame [s].
    """

    def __init__(self, frames: Sequence[KeypointFrame], skr: SkrConfig | None = None):
        retargeter = SkrRetargeter(skr or SkrConfig(num_keypoints=len(frames[0].pos_m)))
        stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
        self._stamps_ns = stamps - stamps[0]
        self.t_s = self._stamps_ns * 1e-9
        self.q = np.empty((len(frames), 36))
        self.ok = np.empty(len(frames), bool)
        for i, frame in enumerate(frames):
            r = retargeter.retarget(frame)
            self.q[i], self.ok[i] = r.q, r.ok
        self.duration_s = float(self.t_s[-1])

    def q_at(self, t_s: float) -> np.ndarray:
        """The 36-D reference at ``t_s`` [s], interpolated between the solves."""
        return interpolate_references(self._stamps_ns, self.q, np.array([int(t_s * 1e9)]))[0]

    def reference_at(self, t_s: float, stamp_ns: int, seq: int = 0) -> Reference:
        """The :class:`~common.messages.Reference` at time ``t_s`` [s] of the stream."""
        q = self.q_at(t_s)
        return Reference(
            stamp_ns=stamp_ns,
            seq=seq,
            source="skr",
            root_pos_m=q[0:3],
            root_quat=q[3:7],
            joint_pos=q[7:],
        )
