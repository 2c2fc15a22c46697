"""Temporal resampling of 36-D references onto the controller's 50 Hz grid (paper: "temporally
resampled").

References arrive at the keypoint rate (≤ 90 Hz, jittery); the controller samples them on
its own grid. Root position and joints are interpolated linearly, the root quaternion
(w, x, y, z) by slerp along the shorter arc. Times outside the buffered span are held at
the nearest end (no extrapolation); a reader that gives ``max_age_s`` gets a
:class:`~common.errors.StaleError` when the newest reference is older than that.
"""

from __future__ import annotations

import numpy as np

from common.errors import RetargetError, StaleError
from common.geometry import slerp
from common.kinematics import NQ

__all__ = [
    "CONTROL_DT_S",
    "ReferenceResampler",
    "StampOrderError",
    "interpolate_references",
    "slerp",
]

CONTROL_DT_S = 0.02  #: the controller's period [s] (50 Hz)


class StampOrderError(RetargetError):
    """A reference stamp is not strictly newer than the previous one (out of order or duplicate)."""


def _check_stamps(stamps_ns: np.ndarray) -> None:
    steps = np.diff(stamps_ns)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        kind = "duplicate" if steps[i] == 0 else "out-of-order"
        raise StampOrderError(
            f"{kind} reference stamp: {int(stamps_ns[i + 1])} ns after {int(stamps_ns[i])} ns; "
            "stamps must increase strictly (drop or re-stamp the late sample)"
        )


def interpolate_references(stamps_ns: np.ndarray, qs: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """References (len(t_ns), 36) at times ``t_ns`` from samples (stamps_ns, qs), held at the ends.

    Raises:
        StampOrderError: ``stamps_ns`` do not increase strictly.
        RetargetError: no samples, or ``qs`` is not (N, 36).
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    qs = np.asarray(qs, dtype=float)
    t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    if qs.ndim != 2 or qs.shape[1] != NQ or qs.shape[0] != stamps_ns.shape[0]:
        raise RetargetError(
            f"references must be (N, {NQ}) with N stamps, got {qs.shape} and {stamps_ns.shape}"
        )
    if stamps_ns.shape[0] == 0:
        raise RetargetError("no reference to resample yet")
    _check_stamps(stamps_ns)
    if stamps_ns.shape[0] == 1:
        return np.repeat(qs, t_ns.shape[0], axis=0)
    t = np.clip(t_ns, stamps_ns[0], stamps_ns[-1])
    hi = np.clip(np.searchsorted(stamps_ns, t, side="right"), 1, stamps_ns.shape[0] - 1)
    lo = hi - 1
    alpha = (t - stamps_ns[lo]).astype(float) / (stamps_ns[hi] - stamps_ns[lo]).astype(float)
    out = qs[lo] + alpha[:, None] * (qs[hi] - qs[lo])
    out[:, 3:7] = slerp(qs[lo, 3:7], qs[hi, 3:7], alpha)
    return out


class ReferenceResampler:
    """A ring of the newest timestamped references that the controller samples on its grid.

    Args:
        capacity: References kept (at 90 Hz, 256 is ~2.8 s).
    """

    def __init__(self, capacity: int = 256):
        if capacity < 2:
            raise RetargetError(f"capacity must be >= 2, got {capacity}")
        self.capacity = capacity
        self._stamps = np.zeros(capacity, dtype=np.int64)
        self._qs = np.zeros((capacity, NQ))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._n = 0

    @property
    def newest_stamp_ns(self) -> int | None:
        return int(self._stamps[self._n - 1]) if self._n else None

    def push(self, stamp_ns: int, q: np.ndarray) -> None:
        """Append a reference; its stamp must be strictly newer than the newest one.

        Raises:
            StampOrderError: duplicate or out-of-order stamp (the sample is not stored).
            RetargetError: ``q`` is not a finite (36,) vector.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (NQ,) or not np.isfinite(q).all():
            raise RetargetError(f"a reference is a finite ({NQ},) vector, got shape {q.shape}")
        if self._n and stamp_ns <= self._stamps[self._n - 1]:
            kind = "duplicate" if stamp_ns == self._stamps[self._n - 1] else "out-of-order"
            raise StampOrderError(
                f"{kind} reference stamp {stamp_ns} ns, newest is"
                f" {int(self._stamps[self._n - 1])} ns"
            )
        if self._n == self.capacity:
            self._stamps[:-1] = self._stamps[1:]
            self._qs[:-1] = self._qs[1:]
            self._n -= 1
        self._stamps[self._n] = stamp_ns
        self._qs[self._n] = q
        self._n += 1

    def sample(self, t_ns: int, max_age_s: float | None = None) -> np.ndarray:
        """The reference (36,) at ``t_ns``."""
        return self.window(t_ns, 1, CONTROL_DT_S, max_age_s)[0]

    def window(
        self, t_ns: int, n: int, dt_s: float = CONTROL_DT_S, max_age_s: float | None = None
    ) -> np.ndarray:
        """References (n, 36) at t_ns, t_ns + dt_s, ... on the controller's grid.

        Args:
            t_ns: Time of the first sample [ns].
            n: Number of samples.
            dt_s: Grid period [s] (50 Hz controller: 0.02).
            max_age_s: Raise :class:`StaleError` if the newest reference is older than this
                at ``t_ns``; no check when None.
        """
        if self._n == 0:
            raise RetargetError("no reference to resample yet")
        if max_age_s is not None:
            age_s = (t_ns - int(self._stamps[self._n - 1])) * 1e-9
            if age_s > max_age_s:
                raise StaleError("reference", age_s, max_age_s)
        grid = t_ns + np.round(np.arange(n) * dt_s * 1e9).astype(np.int64)
        return interpolate_references(self._stamps[: self._n], self._qs[: self._n], grid)
