"""The policy's action space: relative keypoint chunks (eqs. rel_action and rel_decode).

One action step is ``K * 9 + 2`` numbers: for each keypoint of the layout (K5 or K7) its
pose relative to its own query-time pose, both in the query-time pelvis frame, as a 3-D
translation [m] then the 6-D rotation (columns 0 and 1 of the rotation matrix); then the
two absolute gripper widths [m] (left, right). 47-D for K5, 65-D for K7.

One departure from eq. rel_action, for the pelvis (keypoint 0) alone: its rotation is
its orientation in the query-time *heading* frame (the pelvis frame with its tilt
removed, :func:`~common.geometry.tilt_of`), R_tilt(t) R_rel(τ) = R_z(ψ_t)ᵀ R(τ): the yaw
relative to the query's, the pitch and roll absolute. Each chunk is decoded against the
tracked reference, so a relative pitch error would add up from chunk to chunk (a policy
that keeps seeing the same phase of a reach keeps leaning the pelvis: -48° after 30
chunks, a fall); the absolute tilt stays where the demonstrations held it.

The same holds for the other keypoints, which the policy does not observe (no upper-body
proprioception, by the paper's design): a relative chunk decoded against the tracked
reference adds each chunk's error to the last. ``frame="pelvis"``
(``PolicyConfig.action_frame``) therefore expresses keypoints 1..K-1 as their poses in
the query-time pelvis frame, T_pel(τ), decoded as they are; the pelvis stays as above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ShapeError
from common.g1 import layout
from common.geometry import (
    pose9_from_transform,
    rel_action,
    rel_decode,
    tilt_of,
    transform_from_pose9,
    transform_inv,
)
from services.policy.config import ActionFrame

__all__ = ["ActionLayout", "decode_chunk", "encode_chunk", "in_pelvis_frame"]


@dataclass(frozen=True)
class ActionLayout:
    """Where each part of an action vector sits.

    Attributes:
        num_keypoints: 5 (K5) or 7 (K7).
        horizon: Steps per chunk (H; 48 in the paper).
    """

    num_keypoints: int = 5
    horizon: int = 48

    def __post_init__(self) -> None:
        layout(self.num_keypoints)  # raises with the valid choices
        if self.horizon < 1:
            raise ShapeError(f"horizon must be >= 1, got {self.horizon}")

    @property
    def dim(self) -> int:
        return self.num_keypoints * 9 + 2

    @property
    def translation_idx(self) -> np.ndarray:
        return np.array([9 * k + i for k in range(self.num_keypoints) for i in range(3)])

    @property
    def rotation_idx(self) -> np.ndarray:
        return np.array([9 * k + 3 + i for k in range(self.num_keypoints) for i in range(6)])

    @property
    def gripper_idx(self) -> np.ndarray:
        return np.array([9 * self.num_keypoints, 9 * self.num_keypoints + 1])


def in_pelvis_frame(world: np.ndarray, pelvis_world: np.ndarray) -> np.ndarray:
    """Poses (..., K, 4, 4) given in the world, expressed in a pelvis frame (..., 4, 4)."""
    return transform_inv(np.asarray(pelvis_world))[..., None, :, :] @ world


def encode_chunk(
    query_pel: np.ndarray,
    future_pel: np.ndarray,
    widths_m: np.ndarray,
    pelvis_rot: np.ndarray,
    frame: ActionFrame = "keypoint",
) -> np.ndarray:
    """Action chunk (H, K*9+2) of eq. rel_action, the pelvis's rotation in the heading frame
    and, with ``frame="pelvis"``, the other keypoints in the pelvis frame (module docstring).

    Args:
        query_pel: (K, 4, 4) keypoint poses at query time t, in the pelvis frame at t.
        future_pel: (H, K, 4, 4) keypoint poses at t+1..t+H, in the pelvis frame at t.
        widths_m: (H, 2) absolute gripper widths [m] at t+1..t+H.
        pelvis_rot: (3, 3) the world rotation of the pelvis frame at t.
        frame: ``keypoint`` or ``pelvis`` (``PolicyConfig.action_frame``).
    """
    query_pel, future_pel = np.asarray(query_pel, float), np.asarray(future_pel, float)
    h, k = future_pel.shape[:2]
    shapes_ok = query_pel.shape == (k, 4, 4) and np.shape(widths_m) == (h, 2)
    if not shapes_ok or np.shape(pelvis_rot) != (3, 3):
        raise ShapeError(
            f"encode_chunk: query {query_pel.shape}, future {future_pel.shape}, "
            f"widths {np.shape(widths_m)}, pelvis {np.shape(pelvis_rot)} do not agree;"
            " expected (K,4,4), (H,K,4,4), (H,2), (3,3)"
        )
    rel = rel_action(query_pel[None], future_pel)
    if frame == "pelvis":
        rel[:, 1:] = future_pel[:, 1:]
    rel[:, 0, :3, :3] = tilt_of(pelvis_rot) @ rel[:, 0, :3, :3]
    return np.concatenate(
        [pose9_from_transform(rel).reshape(h, k * 9), np.asarray(widths_m, float)], axis=-1
    )


def decode_chunk(
    current_pel: np.ndarray,
    actions: np.ndarray,
    pelvis_rot: np.ndarray,
    frame: ActionFrame = "keypoint",
) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis-referenced targets of eq. rel_decode from an (unnormalized) action chunk,
    the pelvis's rotation read in the heading frame and, with ``frame="pelvis"``, the
    other keypoints read as they are (module docstring).

    Args:
        current_pel: (K, 4, 4) current keypoint poses in the current pelvis frame.
        actions: (H, K*9+2) chunk; its 6-D rotations need not be orthonormal (Gram-Schmidt).
        pelvis_rot: (3, 3) the world rotation of the current pelvis frame.
        frame: ``keypoint`` or ``pelvis``, as the chunk was encoded.

    Returns:
        (H, K, 4, 4) target poses in the current pelvis frame, and (H, 2) gripper widths [m].
    """
    current_pel, actions = np.asarray(current_pel, float), np.asarray(actions, float)
    k = current_pel.shape[0]
    if actions.ndim != 2 or actions.shape[1] != 9 * k + 2 or current_pel.shape != (k, 4, 4):
        raise ShapeError(
            f"decode_chunk: actions {actions.shape} do not fit {k} keypoints "
            f"(expected (H, {9 * k + 2}))"
        )
    if np.shape(pelvis_rot) != (3, 3):
        raise ShapeError(f"decode_chunk: pelvis rotation {np.shape(pelvis_rot)}, expected (3, 3)")
    h = actions.shape[0]
    rel = transform_from_pose9(actions[:, : 9 * k].reshape(h, k, 9))
    rel[:, 0, :3, :3] = tilt_of(pelvis_rot).T @ rel[:, 0, :3, :3]
    targets = rel_decode(current_pel[None], rel)
    if frame == "pelvis":
        targets[:, 1:] = rel[:, 1:]
    return targets, actions[:, 9 * k :].copy()
