"""Resampling of timestamped references onto the 50 Hz grid."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import RetargetError, StaleError
from common.geometry import quat_mul
from services.retarget import ReferenceResampler, StampOrderError, interpolate_references, slerp


def yaw_quat(yaw):
    yaw = np.asarray(yaw, dtype=float)
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


def ref(t_s: float) -> np.ndarray:
    """A reference whose position and joints are linear in time and whose yaw is linear too."""
    q = np.zeros(36)
    q[0:3] = (t_s, 2 * t_s, 0.7)
    q[3:7] = yaw_quat(0.5 * t_s)
    q[7:] = np.linspace(-1, 1, 29) * t_s
    return q


def test_linear_and_slerp_are_exact_for_linear_motion():
    stamps = np.array([0, 11_000_000, 23_000_000, 34_000_000], dtype=np.int64)  # jittery ~90 Hz
    qs = np.array([ref(t * 1e-9) for t in stamps])
    grid = np.array([0, 5_000_000, 20_000_000, 30_000_000])
    out = interpolate_references(stamps, qs, grid)
    expected = np.array([ref(t * 1e-9) for t in grid])
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_slerp_takes_shorter_arc_and_stays_unit():
    a = yaw_quat(0.0)
    b = -yaw_quat(0.4)  # same rotation as yaw 0.4, other hemisphere
    mid = slerp(a, b, 0.5)
    np.testing.assert_allclose(np.abs(mid), np.abs(yaw_quat(0.2)), atol=1e-12)
    qs = slerp(
        np.tile(a, (5, 1)), np.tile(quat_mul(yaw_quat(1.0), a), (5, 1)), np.linspace(0, 1, 5)
    )
    np.testing.assert_allclose(np.linalg.norm(qs, axis=1), 1.0)


def test_ends_are_held_not_extrapolated():
    stamps = np.array([10, 20], dtype=np.int64) * 1_000_000
    qs = np.array([ref(0.01), ref(0.02)])
    out = interpolate_references(stamps, qs, np.array([0, 50_000_000]))
    np.testing.assert_allclose(out[0], qs[0])
    np.testing.assert_allclose(out[1], qs[1])


def test_out_of_order_and_duplicate_stamps_raise():
    with pytest.raises(StampOrderError, match="duplicate"):
        interpolate_references(np.array([0, 0]), np.zeros((2, 36)), np.array([0]))
    with pytest.raises(StampOrderError, match="out-of-order"):
        interpolate_references(np.array([10, 5]), np.zeros((2, 36)), np.array([0]))
    r = ReferenceResampler()
    r.push(100, ref(0.0))
    with pytest.raises(StampOrderError):
        r.push(100, ref(0.0))
    with pytest.raises(StampOrderError):
        r.push(50, ref(0.0))
    assert len(r) == 1  # rejected samples are not stored
    assert issubclass(StampOrderError, RetargetError)


def test_window_on_the_50hz_grid_and_staleness():
    r = ReferenceResampler(capacity=8)
    with pytest.raises(RetargetError, match="no reference"):
        r.window(0, 3)
    stamps = np.arange(12) * 11_111_111  # 90 Hz, more than the capacity
    for t in stamps:
        r.push(int(t), ref(t * 1e-9))
    assert len(r) == 8 and r.newest_stamp_ns == stamps[-1]
    t0 = int(stamps[5])
    w = r.window(t0, 3, 0.02)
    np.testing.assert_allclose(w, [ref(t0 * 1e-9 + 0.02 * i) for i in range(3)], atol=1e-9)
    with pytest.raises(StaleError):
        r.sample(int(stamps[-1]) + 100_000_000, max_age_s=0.05)
    np.testing.assert_allclose(
        r.sample(int(stamps[-1]), max_age_s=0.05), ref(stamps[-1] * 1e-9), atol=1e-12
    )


def test_bad_reference_rejected():
    r = ReferenceResampler()
    with pytest.raises(RetargetError):
        r.push(0, np.zeros(35))
    q = ref(0.0)
    q[10] = np.nan
    with pytest.raises(RetargetError):
        r.push(0, q)
