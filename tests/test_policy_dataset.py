"""mcap recordings -> store -> samples: alignment, validity, action targets."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from common.geometry import quat_from_mat
from common.messages import CameraFrame, GripperState, KeypointFrame, LowerBody, encode
from common.topics import GRIPPER, KEYPOINTS, LOWER_BODY, WRIST_CAMERA
from services.policy.action import decode_chunk
from services.policy.config import PolicyConfig
from services.policy.dataset import ExportConfig, PolicyDataset, export_recordings, fit_normalizers
from services.policy.store import Store

T0 = 1_700_000_000_000_000_000
VEL = np.array([0.0, 0.1, 0.05])  # left TCP velocity in the pelvis frame [m/s]


def rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def pelvis_pos(t):
    return np.array([0.1 * t, 0.0, 0.8])


def left_tcp_world(t):
    t = np.atleast_1d(t)
    return np.stack(
        [rz(0.3 * ti) @ (np.array([0.3, 0.2, 0.1]) + VEL * ti) + pelvis_pos(ti) for ti in t]
    )


def write_episode(path, duration_s=2.0, with_gripper=True, robot_id="g1"):
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        chans = {}

        def put(key, msg):
            if key not in chans:
                sid = w.register_schema(
                    name=msg.SCHEMA, encoding="bifrost.msgpack-json", data=b"{}"
                )
                chans[key] = w.register_channel(
                    topic=key, message_encoding="msgpack", schema_id=sid
                )
            w.add_message(
                channel_id=chans[key],
                log_time=msg.stamp_ns,
                publish_time=msg.stamp_ns,
                data=encode(msg),
            )

        for t in np.arange(0, duration_s, 1 / 90):  # keypoints and q_low at 90 Hz
            stamp = T0 + int(t * 1e9)
            pel_r = rz(0.3 * t)
            pel_p = np.array([0.1 * t, 0.0, 0.8])
            local = np.array(
                [[0, 0, 0], [0, 0.1, -0.75], [0, -0.1, -0.75], [0.3, 0.2, 0.1], [0.3, -0.2, 0.1]],
                float,
            )
            local[3] += VEL * t
            pos = local @ pel_r.T + pel_p
            quat = np.tile(quat_from_mat(pel_r), (5, 1))
            put(
                KEYPOINTS.key(robot_id),
                KeypointFrame(stamp_ns=stamp, pos_m=pos, quat=quat, valid=np.ones(5, bool)),
            )
            put(LOWER_BODY.key(robot_id), LowerBody(stamp_ns=stamp, joint_pos=np.full(15, t)))
        for i, t in enumerate(np.arange(0, duration_s, 1 / 30)):
            stamp = T0 + int(t * 1e9)
            if with_gripper:
                put(
                    GRIPPER.key(robot_id),
                    GripperState(
                        stamp_ns=stamp,
                        width_m=np.array([0.01 + 0.02 * t, 0.05]),
                        valid=np.ones(2, bool),
                    ),
                )
            for side, skew in (("left", 0), ("right", 3_000_000)):
                img = np.full((240, 320, 3), (i * 5) % 255, np.uint8)
                ok, jpg = cv2.imencode(".jpg", img)
                put(
                    WRIST_CAMERA.key(robot_id, side=side),
                    CameraFrame(
                        stamp_ns=stamp + 5_000_000 + skew,
                        side=side,
                        width=320,
                        height=240,
                        data=jpg.tobytes(),
                    ),
                )
        w.finish()


def test_export_and_samples(tmp_path):
    good, bad = tmp_path / "ep0.mcap", tmp_path / "ep1.mcap"
    write_episode(good)
    write_episode(bad, with_gripper=False)
    out = tmp_path / "store"
    report = export_recordings(
        ExportConfig(recordings=(str(good), str(bad)), out=str(out)), progress=False
    )
    assert report["kept"] == [str(good)] and "gripper" in report["skipped"][str(bad)]
    store = Store(out)
    assert store.arrays["img_left"] == (np.dtype("uint8"), (224, 224, 3))
    t_img = (store.all("stamp_ns") - T0) * 1e-9
    assert np.allclose(
        store.all("q_low")[:, 0], t_img, atol=1e-9
    )  # q_low interpolated to the image stamp
    assert np.allclose(store.all("gripper")[:, 0], 0.01 + 0.02 * t_img, atol=1e-9)

    cfg = PolicyConfig(horizon=16)
    ds = PolicyDataset(store, cfg)
    s = ds[5]
    assert s["images"].shape == (2, 3, 224, 224) and s["images"].dtype == torch.uint8
    assert s["q_low"].shape == (3, 15) and s["action"].shape == (16, 47)
    assert torch.allclose(s["q_low"][:, 0], torch.tensor(t_img[3:6], dtype=torch.float32))
    # The left TCP's future positions relative to its query-time pose, in the query-time
    # pelvis frame (the pelvis turns and walks, so this is not just VEL * dt).
    a = s["action"].double().numpy()
    tq, tf = t_img[5], t_img[6:22]
    world = lambda t: left_tcp_world(t)  # noqa: E731
    expect = (world(tf) - world(np.array([tq]))) @ rz(0.3 * tq)
    assert np.allclose(a[:, 27:30], expect, atol=1e-4)
    assert np.allclose(a[:, 45], 0.01 + 0.02 * tf, atol=1e-6)  # absolute widths
    query = np.tile(np.eye(4), (5, 1, 1))
    query[3, :3, 3] = (world(np.array([tq]))[0] - pelvis_pos(tq)) @ rz(0.3 * tq)
    poses, _ = decode_chunk(query, a)  # eq. rel_decode back to pelvis-referenced targets
    assert np.allclose(poses[:, 3, :3, 3], (world(tf) - pelvis_pos(tq)) @ rz(0.3 * tq), atol=1e-4)
    an, qn = fit_normalizers(ds)
    x = an.normalize(ds.actions)
    assert (
        x[..., ds.layout.translation_idx].min() >= -1 - 1e-9
        and x[..., ds.layout.translation_idx].max() <= 1 + 1e-9
    )
