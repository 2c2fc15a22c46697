"""Round trips of the geometry helpers (property tests)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common import geometry as geo

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-2)
positions = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0, allow_nan=False))


def pose(q, p):
    return geo.transform(p, geo.mat_from_quat(q))


@given(quats)
def test_quat_mat_round_trip(q):
    q = geo.quat_normalize(q)
    back = geo.quat_from_mat(geo.mat_from_quat(q))
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)


@given(quats)
def test_rotation_matrices_are_rotations(q):
    r = geo.mat_from_quat(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)


@given(quats, quats)
def test_quat_mul_matches_matrix_product(a, b):
    lhs = geo.mat_from_quat(geo.quat_mul(a, b))
    np.testing.assert_allclose(lhs, geo.mat_from_quat(a) @ geo.mat_from_quat(b), atol=1e-9)


@given(quats)
def test_rot6d_round_trip(q):
    r = geo.mat_from_quat(q)
    np.testing.assert_allclose(geo.mat_from_rot6d(geo.rot6d_from_mat(r)), r, atol=1e-9)


@given(
    arrays(np.float64, 6, elements=finite).filter(
        lambda v: np.linalg.norm(v[:3]) > 0.1 and np.linalg.norm(np.cross(v[:3], v[3:])) > 0.1
    )
)
def test_any_6d_vector_decodes_to_a_rotation(v):
    r = geo.mat_from_rot6d(v)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(r), 1.0)


@settings(max_examples=50)
@given(quats, positions, quats, positions)
def test_rel_action_then_rel_decode_is_identity(qa, pa, qb, pb):
    t_query, t_future = pose(qa, pa), pose(qb, pb)
    rel = geo.rel_action(t_query, t_future)
    np.testing.assert_allclose(geo.rel_decode(t_query, rel), t_future, atol=1e-9)


@given(quats, positions)
def test_transform_inverse(q, p):
    t = pose(q, p)
    np.testing.assert_allclose(geo.transform_inv(t) @ t, np.eye(4), atol=1e-9)


@given(quats, positions)
def test_pose9_round_trip(q, p):
    t = pose(q, p)
    np.testing.assert_allclose(geo.transform_from_pose9(geo.pose9_from_transform(t)), t, atol=1e-9)


def test_batched_shapes_and_angle():
    q = np.tile([np.cos(0.25), 0.0, 0.0, np.sin(0.25)], (4, 3, 1))
    r = geo.mat_from_quat(q)
    assert r.shape == (4, 3, 3, 3)
    assert geo.quat_from_mat(r).shape == (4, 3, 4)
    np.testing.assert_allclose(geo.rotation_angle(np.eye(3), r), 0.5)
