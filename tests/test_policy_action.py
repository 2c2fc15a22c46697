"""Acceptance 1: rel_action/rel_decode round trip, exact normalizer inverse, valid rotations."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import mat_from_quat, transform
from services.policy.action import ActionLayout, decode_chunk, encode_chunk, in_pelvis_frame
from services.policy.normalizer import Normalizer


def random_poses(rng, shape, spread=0.8):
    q = rng.normal(size=shape + (4,))
    return transform(rng.uniform(-spread, spread, shape + (3,)), mat_from_quat(q))


@pytest.mark.parametrize("frame", ["keypoint", "pelvis"])
@pytest.mark.parametrize("k", [5, 7])
def test_round_trip_and_dims(k, frame):
    rng = np.random.default_rng(k)
    lay = ActionLayout(num_keypoints=k, horizon=48)
    assert lay.dim == {5: 47, 7: 65}[k]
    pelvis_t = random_poses(rng, ())
    world_t = random_poses(rng, (k,))
    world_f = random_poses(rng, (48, k))
    query, future = in_pelvis_frame(world_t, pelvis_t), in_pelvis_frame(world_f, pelvis_t)
    widths = rng.uniform(0, 0.09, (48, 2))
    a = encode_chunk(query, future, widths, pelvis_t[:3, :3], frame)
    assert a.shape == (48, lay.dim)
    decoded, w = decode_chunk(query, a, pelvis_t[:3, :3], frame)
    assert np.abs(decoded - future).max() <= 1e-9
    assert np.array_equal(w, widths)


def test_the_pelvis_tilt_does_not_add_up_from_chunk_to_chunk():
    """The pelvis's rotation is read in the heading frame: a chunk decoded against a
    tracked pelvis that already leans commands the demonstrated tilt, not that lean plus
    the chunk's, while its yaw stays relative to the query's (module docstring)."""
    from common.geometry import tilt_of

    def rot(yaw, pitch):
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        return np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
            [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]
        )

    k, h = 5, 4
    query = np.tile(np.eye(4), (k, 1, 1))
    future = np.tile(np.eye(4), (h, k, 1, 1))
    future[:, 0, :3, :3] = rot(0.0, 0.05)  # the pelvis pitches 0.05 rad more than at the query
    a = encode_chunk(query, future, np.full((h, 2), 0.05), rot(0.3, 0.1))  # query: 0.1 rad
    for yaw, lean in ((0.3, 0.1), (-1.0, 0.4), (2.0, -0.2)):
        tracked = rot(yaw, lean)
        decoded, _ = decode_chunk(query, a, tracked)
        world = tracked @ decoded[:, 0, :3, :3]
        assert np.allclose(tilt_of(world), rot(0.0, 0.15), atol=1e-12)  # 0.1 + 0.05, always
        assert np.allclose(np.arctan2(world[:, 1, 0], world[:, 0, 0]), yaw, atol=1e-12)
    for j in range(1, k):  # the other keypoints are relative to their query pose
        assert np.allclose(decode_chunk(query, a, rot(2.0, -0.2))[0][:, j], np.eye(4))


def test_in_the_pelvis_frame_the_keypoints_do_not_add_up_from_chunk_to_chunk():
    """With ``frame="pelvis"`` a chunk decoded against a tracked reference whose hands
    have already drifted commands the demonstrated hand poses, not the drift plus the
    chunk's motion; the pelvis stays relative to the tracked one; a policy config with
    another frame is refused."""
    from common.errors import ConfigError
    from services.policy.config import PolicyConfig

    rng = np.random.default_rng(3)
    k, h = 5, 6
    query = np.concatenate([np.eye(4)[None], random_poses(rng, (k - 1,), 0.4)])
    future = np.concatenate([random_poses(rng, (h, 1), 0.05), random_poses(rng, (h, k - 1))], 1)
    a = encode_chunk(query, future, np.full((h, 2), 0.05), np.eye(3), "pelvis")
    drifted = query.copy()
    drifted[1:] = random_poses(rng, (k - 1,), 0.4)  # the tracked hands are elsewhere now
    drifted[0] = random_poses(rng, (), 0.05)
    targets, _ = decode_chunk(drifted, a, np.eye(3), "pelvis")
    assert np.allclose(targets[:, 1:], future[:, 1:], atol=1e-12)
    assert np.allclose(targets[:, 0], drifted[0] @ future[:, 0], atol=1e-12)
    relative, _ = decode_chunk(
        drifted, encode_chunk(query, future, a[:, -2:], np.eye(3)), np.eye(3)
    )
    assert np.abs(relative[:, 1:] - future[:, 1:]).max() > 0.1  # eq. rel_decode follows the drift
    with pytest.raises(ConfigError, match="valid: keypoint, pelvis"):
        PolicyConfig(action_frame="world")  # pyright: ignore[reportArgumentType]


def test_normalizer_inverts_and_ranges():
    rng = np.random.default_rng(0)
    lay = ActionLayout(5, 48)
    data = rng.normal(size=(200, 48, lay.dim)) * rng.uniform(0.01, 3, lay.dim)
    data[..., lay.gripper_idx[0]] = 0.04  # a constant dim stays finite
    mask = np.zeros(lay.dim, bool)
    mask[np.r_[lay.translation_idx, lay.gripper_idx]] = True  # rotations unscaled
    norm = Normalizer.fit(data, mask)
    x = norm.normalize(data)
    assert isinstance(x, np.ndarray)  # numpy in, numpy out
    scaled = mask.copy()
    scaled[lay.gripper_idx[0]] = False
    assert np.allclose(x[..., scaled].min(axis=(0, 1)), -1) and np.allclose(
        x[..., scaled].max(axis=(0, 1)), 1
    )
    assert np.array_equal(
        x[..., lay.rotation_idx], data[..., lay.rotation_idx]
    )  # rotations unscaled
    assert np.abs(norm.unnormalize(x) - data).max() <= 1e-12
    again = Normalizer.from_state_dict(norm.state_dict())
    assert np.array_equal(again.scale, norm.scale) and np.array_equal(again.offset, norm.offset)
    import torch

    back = norm.unnormalize(norm.normalize(torch.from_numpy(data)))
    assert isinstance(back, torch.Tensor)  # torch in, torch out
    assert torch.allclose(back, torch.from_numpy(data), atol=1e-12)


def test_an_input_that_hardly_varies_is_not_blown_up_by_its_normalizer():
    """q_low's normalizer widens a joint range narrower than ``min_span`` to that span: a
    standing knee that varies by 3 mrad in the data, 10 mrad off at deployment, is an
    input near its centre, not one 6 ranges away; wide ranges still map to [-1, 1]."""
    rng = np.random.default_rng(2)
    data = np.c_[0.586 + 0.003 * rng.random(500), rng.uniform(-0.5, 0.4, 500)]
    tight, wide = Normalizer.fit(data), Normalizer.fit(data, min_span=0.2)
    off = np.array([0.576, 0.0])  # the knee 10 mrad below the data's lowest
    assert tight.normalize(off)[0] < -5
    assert abs(wide.normalize(off)[0]) < 0.2
    x = wide.normalize(data)
    assert np.isclose(x[:, 1].min(), -1) and np.isclose(x[:, 1].max(), 1)
    assert np.abs(x[:, 0]).max() < 0.02
    assert np.abs(wide.unnormalize(x) - data).max() <= 1e-12


def test_decoded_rotations_are_valid_for_noisy_6d():
    rng = np.random.default_rng(1)
    current = random_poses(rng, (5,))
    a = rng.normal(size=(48, 47))  # what an untrained network might output
    poses, _ = decode_chunk(current, a, np.eye(3))
    r = poses[..., :3, :3]
    assert np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max() < 1e-9
    assert np.abs(np.linalg.det(r) - 1).max() < 1e-9
