"""SE(3), quaternion and 6-D rotation helpers, and interpolation in time.

Conventions (ARCHITECTURE.md, "Frames and units"): quaternions are (w, x, y, z); poses
are 4x4 homogeneous matrices; the 6-D rotation is the first two columns of the rotation
matrix, column 0 then column 1 (Zhou et al. 2019). Every function broadcasts over
leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "interp_linear",
    "interp_quat",
    "mat_from_quat",
    "mat_from_rot6d",
    "pose9_from_transform",
    "quat_from_mat",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "rel_action",
    "rel_decode",
    "rot6d_from_mat",
    "rotation_angle",
    "slerp",
    "tilt_of",
    "transform",
    "transform_from_pose9",
    "transform_inv",
]


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative w (one representative of q and -q)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (w, x, y, z) quaternions."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def mat_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalized first)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def quat_from_mat(m: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion with w >= 0 of a rotation matrix (Shepperd's method)."""
    m = np.asarray(m, dtype=float)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            out[i] = (
                0.25 * s,
                (r[2, 1] - r[1, 2]) / s,
                (r[0, 2] - r[2, 0]) / s,
                (r[1, 0] - r[0, 1]) / s,
            )
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[i] = (
                (r[2, 1] - r[1, 2]) / s,
                0.25 * s,
                (r[0, 1] + r[1, 0]) / s,
                (r[0, 2] + r[2, 0]) / s,
            )
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            out[i] = (
                (r[0, 2] - r[2, 0]) / s,
                (r[0, 1] + r[1, 0]) / s,
                0.25 * s,
                (r[1, 2] + r[2, 1]) / s,
            )
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            out[i] = (
                (r[1, 0] - r[0, 1]) / s,
                (r[0, 2] + r[2, 0]) / s,
                (r[1, 2] + r[2, 1]) / s,
                0.25 * s,
            )
    return quat_normalize(out).reshape(batch + (4,))


def rot6d_from_mat(m: np.ndarray) -> np.ndarray:
    """6-D rotation: column 0 then column 1 of the rotation matrix."""
    m = np.asarray(m, dtype=float)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def mat_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """Rotation matrix from a 6-D rotation by Gram-Schmidt; always a valid rotation."""
    r6 = np.asarray(r6, dtype=float)
    a, b = r6[..., :3], r6[..., 3:6]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def transform(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """4x4 pose from a position [m] and a rotation matrix."""
    pos = np.asarray(pos, dtype=float)
    rot = np.asarray(rot, dtype=float)
    t = np.zeros(np.broadcast_shapes(pos.shape[:-1], rot.shape[:-2]) + (4, 4))
    t[..., :3, :3] = rot
    t[..., :3, 3] = pos
    t[..., 3, 3] = 1.0
    return t


def transform_inv(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform without a general matrix inverse."""
    t = np.asarray(t, dtype=float)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    return transform(-np.einsum("...ij,...j->...i", rt, t[..., :3, 3]), rt)


def pose9_from_transform(t: np.ndarray) -> np.ndarray:
    """9-D pose of the paper's action space: translation (3) then 6-D rotation."""
    t = np.asarray(t, dtype=float)
    return np.concatenate([t[..., :3, 3], rot6d_from_mat(t[..., :3, :3])], axis=-1)


def transform_from_pose9(p9: np.ndarray) -> np.ndarray:
    p9 = np.asarray(p9, dtype=float)
    return transform(p9[..., :3], mat_from_rot6d(p9[..., 3:9]))


def rel_action(t_query: np.ndarray, t_future: np.ndarray) -> np.ndarray:
    """Eq. rel_action: T_rel = (T_query)^-1 T_future, both in the query-time pelvis frame."""
    return transform_inv(t_query) @ t_future


def rel_decode(t_current: np.ndarray, t_rel: np.ndarray) -> np.ndarray:
    """Eq. rel_decode: T_hat = T_current T_rel (inverse of :func:`rel_action`)."""
    return np.asarray(t_current, dtype=float) @ t_rel


def tilt_of(rot: np.ndarray) -> np.ndarray:
    """The tilt of rotations (..., 3, 3): R with its heading removed, R_z(ψ)ᵀ R, where
    ψ = atan2(R₁₀, R₀₀) is the heading of its x axis. A rotation about the world z axis
    has no tilt (the identity); pitch and roll are kept."""
    rot = np.asarray(rot, dtype=float)
    yaw = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    rz_t = np.zeros(rot.shape)
    rz_t[..., 0, 0], rz_t[..., 0, 1], rz_t[..., 1, 0], rz_t[..., 1, 1] = c, s, -s, c
    rz_t[..., 2, 2] = 1.0
    return rz_t @ rot


def rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle [rad] of the rotation between two rotation matrices."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation of (w, x, y, z) quaternions, shorter arc; broadcasts over rows.

    Args:
        q0, q1: (..., 4) unit quaternions.
        alpha: (...,) fractions in [0, 1].
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    alpha = np.asarray(alpha, dtype=float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _bracket(t_src: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each time in ``t``: the index of the sample after it (1 … N-1) and the
    fraction of the way there from the one before, clipped to [0, 1] (held at the ends).
    ``t_src`` holds two or more increasing times."""
    hi = np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1)
    lo = hi - 1
    w = np.clip((t - t_src[lo]) / np.maximum(t_src[hi] - t_src[lo], 1e-12), 0.0, 1.0)
    return hi, w


def interp_linear(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Values (len(t), ...) linearly interpolated in time, held constant outside the samples."""
    t_src = np.asarray(t_src, dtype=np.float64)
    v_src = np.asarray(v_src, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if len(t_src) == 1:
        return np.repeat(v_src[:1], len(t), axis=0)
    hi, w = _bracket(t_src, t)
    w = w.reshape((-1,) + (1,) * (v_src.ndim - 1))
    return v_src[hi - 1] * (1 - w) + v_src[hi] * w


def interp_quat(t_src: np.ndarray, q_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternions (len(t), ..., 4) slerped in time, held outside the samples,
    each with w ≥ 0 (:func:`quat_normalize`)."""
    t_src, t = np.asarray(t_src, np.float64), np.asarray(t, np.float64)
    q_src = np.asarray(q_src, np.float64)
    if len(t_src) == 1:
        return np.repeat(q_src[:1], len(t), axis=0)
    hi, w = _bracket(t_src, t)
    w = w.reshape((-1,) + (1,) * (q_src.ndim - 2))
    return quat_normalize(slerp(q_src[hi - 1], q_src[hi], w))
