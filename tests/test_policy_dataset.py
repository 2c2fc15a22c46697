"""mcap recordings -> store -> samples: the fixed step grid, robot keypoint frames, the
episodes left out, and the LeRobotDataset v3.0 export.

Two kinds of recordings: one written here with a known trajectory (exact interpolation and
dropped-row figures), and a real one: the ``source:task`` demonstrator of pick_place over
a real bus, through SKR (``python -m services.retarget``) into the recorder.
"""

from __future__ import annotations

import dataclasses
import json
import time

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from benchmarks.harness import router, service_on_bus
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.g1 import NUM_JOINTS, Keypoint, layout
from common.geometry import mat_from_quat, quat_from_mat, transform, transform_inv
from common.kinematics import G1Kinematics
from common.messages import (
    CameraFrame,
    GripperState,
    KeypointFrame,
    LowerBody,
    Reference,
    decode,
    encode,
)
from common.topics import GRIPPER, KEYPOINTS, LOWER_BODY, REFERENCE, WRIST_CAMERA
from services.policy.action import decode_chunk
from services.policy.config import PolicyConfig
from services.policy.dataset import (
    ExportConfig,
    PolicyDataset,
    export_recordings,
    step_grid_ns,
)
from services.policy.store import Store, StoreWriter

T0 = 1_700_000_000_000_000_000
DT = 1 / 30
VX, YAW_RATE = 0.2, 0.4  # the known trajectory: root x [m/s], heading [rad/s]


def rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def write_mcap(path, messages, metadata=()):
    """An mcap with the recorder's key and schema conventions: (key, message) pairs."""
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        chans = {}
        for key, msg in messages:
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
        for name, data in metadata:
            w.add_metadata(name, data)
        w.finish()


def known_episode(path, duration_s=2.0, hole=range(10, 15)):
    """References at irregular ~90 Hz stamps of a root moving at VX and turning at YAW_RATE
    (joints fixed), q_low and widths linear in time, images at 30 Hz from 5 ms on with the
    frames of ``hole`` missing."""
    rng = np.random.default_rng(0)
    kin = G1Kinematics()
    joints = kin.standing_configuration()[7:]
    msgs = []
    t_ref = np.sort(np.r_[0.0, rng.uniform(0, duration_s, int(90 * duration_s)), duration_s])
    for t in t_ref:
        stamp = T0 + int(round(t * 1e9))
        root = [VX * t, 0.0, 0.78]
        msgs.append(
            (
                REFERENCE.key("g1"),
                Reference(
                    stamp_ns=stamp,
                    root_pos_m=np.array(root),
                    root_quat=quat_from_mat(rz(YAW_RATE * t)),
                    joint_pos=joints,
                ),
            )
        )
        msgs.append((LOWER_BODY.key("g1"), LowerBody(stamp_ns=stamp, joint_pos=np.full(15, t))))
        msgs.append(
            (
                GRIPPER.key("g1"),
                GripperState(
                    stamp_ns=stamp,
                    width_m=np.array([0.01 + 0.02 * t, 0.05]),
                    valid=np.ones(2, bool),
                ),
            )
        )
    for i in range(int(duration_s / DT)):
        if i in hole:
            continue
        stamp = T0 + 5_000_000 + int(round(i * DT * 1e9))
        ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), (i * 5) % 255, np.uint8))
        for side in ("left", "right"):
            msgs.append(
                (
                    WRIST_CAMERA.key("g1", side=side),
                    CameraFrame(stamp_ns=stamp, side=side, width=64, height=48, data=jpg.tobytes()),
                )
            )
    write_mcap(path, msgs)
    return joints


def test_step_grid_spacing_is_exact():
    grid = step_grid_ns(T0, T0 + 10**10, DT)
    assert len(grid) == 301 and grid[0] == T0 and grid[-1] == T0 + 10**10
    # Each stamp is t_0 + i dt to the rounding ns: no drift, whatever the row count.
    assert np.abs(grid - T0 - np.arange(301) * DT * 1e9).max() <= 0.5
    assert np.abs(np.diff(grid) - DT * 1e9).max() <= 1.0
    assert len(step_grid_ns(T0, T0 - 1, DT)) == 0


def test_known_trajectory_on_the_grid(tmp_path):
    """Pelvis positions linear and heading by slerp, q_low and widths linear, all exact at the
    grid stamps; the rows in the 5-frame image hole are dropped as samples and counted."""
    path = tmp_path / "known.mcap"
    known_episode(path)
    report = export_recordings(
        ExportConfig(
            recordings=(str(path),), out=str(tmp_path / "store"), image_size=32, validity=False
        ),
        progress=False,
    )
    assert report["kept"] == [str(path)]
    (ep,) = report["episodes"]
    assert ep["dropped_image_rows"] == 5 and report["dropped_image_rows"] == 5
    store = Store(tmp_path / "store")
    stamps = store.all("stamp_ns")
    assert np.abs(np.diff(stamps) - DT * 1e9).max() <= 1.0
    assert stamps[0] == T0 + 5_000_000  # the span every stream covers starts at the first image
    assert ep["rows"] == len(stamps) == store.episode_ends[0]
    t = (stamps - T0) * 1e-9
    pelvis = layout(5).index(Keypoint.PELVIS)
    kin = G1Kinematics()
    ref_pelvis = kin.keypoint_poses(kin.standing_configuration(), (Keypoint.PELVIS,))[0]
    offset = ref_pelvis[:3, 3] - kin.standing_configuration()[:3]  # pelvis frame vs root
    expect = np.stack([[VX * ti, 0.0, 0.78] + rz(YAW_RATE * ti) @ offset for ti in t])
    assert np.allclose(store.all("kp_pos")[:, pelvis], expect, atol=1e-4)
    yaw = [np.arctan2(r[1, 0], r[0, 0]) for r in mat_from_quat(store.all("kp_quat")[:, pelvis])]
    assert np.allclose(yaw, YAW_RATE * t, atol=1e-6)
    assert np.allclose(store.all("q_low"), t[:, None], atol=1e-9)
    assert np.allclose(store.all("gripper")[:, 0], 0.01 + 0.02 * t, atol=1e-9)
    ok = store.all("image_ok")
    assert np.flatnonzero(~ok).tolist() == list(range(10, 15))
    # Each kept row holds its own frame (the images' grey level encodes the frame index).
    grey = store.all("img_left")[:, 16, 16, 0].astype(int)
    assert np.allclose(grey[ok], (np.flatnonzero(ok) * 5) % 255, atol=3)

    ds = PolicyDataset(store, PolicyConfig(horizon=8, image_size=32))
    assert len(ds) == ok.sum()
    # A sample just before the hole: its chunk spans the dropped rows (their keypoints stay).
    i = int(np.flatnonzero(ds._rows == 9)[0])
    a = ds[i]["action"].double().numpy()
    # The pelvis's chunk: its future positions relative to its row-9 pose, in that pose's frame.
    assert np.allclose(a[:, 0:3], (expect[10:18] - expect[9]) @ rz(YAW_RATE * t[9]), atol=1e-4)
    with pytest.raises(ConfigError, match="step_dt_s"):
        PolicyDataset(store, PolicyConfig(horizon=8, image_size=32, step_dt_s=0.1))
    with pytest.raises(ConfigError, match="image_size"):
        PolicyDataset(store, PolicyConfig(horizon=8))  # 224 px


def test_a_store_whose_export_kept_no_episode_is_refused_by_name(tmp_path):
    """An export that skipped every episode writes a store without arrays: a dataset of it
    says so and where the reasons are, rather than failing on a missing array."""
    StoreWriter(tmp_path / "empty").close()
    with pytest.raises(ConfigError, match="holds no episode.*export_report.json"):
        PolicyDataset(Store(tmp_path / "empty"), PolicyConfig())


# ---------------------------------------------------------------------------- real recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """One pick_place demonstration recorded over a real bus through SKR (~25 s here)."""
    from services.capture.service import CaptureConfig, run
    from services.capture.task import TaskConfig
    from services.recorder.background import RecorderThread
    from services.recorder.service import RecorderConfig

    out = tmp_path_factory.mktemp("recordings")
    with router() as endpoint:
        bus_config = BusConfig(robot_id="test", connect=(endpoint,))
        with Bus(bus_config, "observer") as bus:
            with RecorderThread(RecorderConfig(bus=bus_config, out_dir=str(out))) as rt:
                with service_on_bus(bus, "services.retarget"):
                    source = TaskConfig(task="pick_place", seed=0, camera_hz=10, image_size=64)
                    run(CaptureConfig(bus=bus_config, source=source, duration_s=60))
                deadline = time.monotonic() + 10
                while rt.recorder.recording and time.monotonic() < deadline:
                    time.sleep(0.05)
    (path,) = rt.files
    return path


def copy_recording(src, dst, episode, demo_success=None, jump_at=None):
    """A copy of a recording as another episode, its demo_success replaced or one keypoint
    frame's positions moved by 1 m (a tracking glitch)."""
    from mcap.reader import make_reader

    msgs, metadata = [], []
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        kp_seen = 0
        for _s, channel, message in reader.iter_messages():
            msg = decode(message.data)
            if isinstance(msg, KeypointFrame):
                kp_seen += 1
                if kp_seen == jump_at:
                    msg = dataclasses.replace(msg, pos_m=msg.pos_m + 1.0)
            msgs.append((channel.topic, msg))
        fh.seek(0)
        for record in make_reader(fh).iter_metadata():
            data = dict(record.metadata, episode=episode)
            if record.name == "bifrost.episode_end" and demo_success is not None:
                data["demo_success"] = demo_success
            metadata.append((record.name, data))
    write_mcap(dst, msgs, metadata)
    return dst


def real_export(recording, out, **kw):
    cfg = ExportConfig(
        recordings=(str(recording),),
        out=str(out),
        image_size=32,
        step_dt_s=0.1,  # the demonstrator's 10 Hz cameras
        # This loaded 2-core host stalls the capture loop for up to ~0.6 s, and the
        # demonstrator's right elbow works near its limit: bounds the test does not check.
        validity_bounds={"max_gap_s": 2.0, "max_limit_fraction": 1.0},
        max_gap_s=2.0,
        max_dropped_fraction=0.5,
    )
    return export_recordings(dataclasses.replace(cfg, **kw), progress=False)


def test_rejected_episodes_are_left_out_and_listed(recording, tmp_path):
    failed = copy_recording(recording, tmp_path / "failed.mcap", "failed", demo_success="false")
    glitch = copy_recording(recording, tmp_path / "glitch.mcap", "glitch", jump_at=50)
    files = (str(recording), str(failed), str(glitch))
    report = real_export(recording, tmp_path / "store", recordings=files)
    assert report["kept"] == [str(recording)]
    assert "task predicate failed" in report["skipped"][str(failed)]
    assert "validity report" in report["skipped"][str(glitch)]
    assert "jump" in report["skipped"][str(glitch)]
    written = json.loads((tmp_path / "store" / "export_report.json").read_text())
    assert written["skipped"] == report["skipped"]
    (ep,) = report["episodes"]
    assert (ep["task"], ep["seed"]) == ("pick_place", "0") and ep["rows"] > 50


@pytest.mark.parametrize("frame", ["keypoint", "pelvis"])
def test_actions_are_robot_keypoint_frames_and_decode_back(recording, tmp_path, frame):
    """A sample's chunk, decoded (eq. rel_decode, or in the pelvis frame) against the robot's
    keypoint FK at its row as the policy service does, gives the FK of SKR's recorded
    references at the future rows; the human keypoints the operator's tracker gave are
    elsewhere (leg scaling, offsets)."""
    from mcap.reader import make_reader

    real_export(recording, tmp_path / "store")
    store = Store(tmp_path / "store")
    refs, human = [], []
    with open(recording, "rb") as fh:
        for _s, channel, message in make_reader(fh).iter_messages():
            if channel.topic == REFERENCE.key("test"):
                refs.append(decode(message.data))
            elif channel.topic == KEYPOINTS.key("test"):
                human.append(decode(message.data))
    refs.sort(key=lambda m: m.stamp_ns)
    human.sort(key=lambda m: m.stamp_ns)
    t_ref = np.array([m.stamp_ns for m in refs])
    kin, kps = G1Kinematics(), layout(5)
    cfg = PolicyConfig(horizon=8, step_dt_s=0.1, image_size=32, action_frame=frame)
    ds = PolicyDataset(store, cfg)
    stamps = store.all("stamp_ns")
    checked = 0
    for i in range(0, len(ds), 7):
        row = int(ds._rows[i])
        future = np.minimum(np.arange(row + 1, row + 9), store.episode_ends[0] - 1)
        nearest = [int(np.argmin(np.abs(t_ref - stamps[r]))) for r in (row, *future)]
        if (
            max(abs(t_ref[j] - stamps[r]) for j, r in zip(nearest, (row, *future), strict=True))
            > 5e6
        ):
            continue  # only rows with a reference within 5 ms: the check needs no interpolation
        q = [np.r_[refs[j].root_pos_m, refs[j].root_quat, refs[j].joint_pos] for j in nearest]
        assert len(q[0]) == 7 + NUM_JOINTS
        world = np.stack([kin.keypoint_poses(qj, (Keypoint.PELVIS, *kps)) for qj in q])
        current_pel = transform_inv(world[0, 0]) @ world[0, 1:]  # robot FK in its pelvis frame
        targets, widths = decode_chunk(
            current_pel, ds[i]["action"].double().numpy(), world[0, 0, :3, :3], frame
        )
        expect = transform_inv(world[0, 0])[None, None] @ world[1:, 1:]
        assert np.abs(targets[:, :, :3, 3] - expect[:, :, :3, 3]).max() < 0.01
        assert np.allclose(widths, store.all("gripper")[future], atol=1e-5)
        checked += 1
    assert checked >= 3
    # The human feet are where the operator's legs put them: the robot's are higher (λ_leg).
    h = human[len(human) // 2]
    h_pel = transform(h.pos_m[0], mat_from_quat(h.quat[0]))
    foot_h = (transform_inv(h_pel) @ transform(h.pos_m[1], mat_from_quat(h.quat[1])))[2, 3]
    r_world = kin.keypoint_poses(
        refs[len(refs) // 2].as_vector(), (Keypoint.PELVIS, Keypoint.LEFT_FOOT)
    )
    foot_r = (transform_inv(r_world[0]) @ r_world[1])[2, 3]
    assert foot_h < foot_r - 0.1


def test_clipped_predictions_turn_no_keypoint_more_than_the_data(recording, tmp_path):
    """The action normalizer bounds every component, rotations included: any network output
    the sampler clips to [-1, 1] decodes to a turn of each keypoint within what the data
    holds. In a standing task the feet never turn (relative to their query pose) in the
    data, so no prediction turns them."""
    from common.geometry import rotation_angle
    from services.policy.dataset import fit_normalizers

    real_export(recording, tmp_path / "store")
    cfg = PolicyConfig(horizon=8, step_dt_s=0.1, image_size=32)
    ds = PolicyDataset(Store(tmp_path / "store"), cfg)
    action_norm, _ = fit_normalizers(ds)
    k = cfg.num_keypoints
    query = np.tile(np.eye(4), (k, 1, 1))

    def turns(actions):
        return np.stack(
            [
                rotation_angle(np.eye(3), decode_chunk(query, a, np.eye(3))[0][..., :3, :3])
                for a in actions
            ]
        )

    data = turns(ds.actions.astype(np.float64))  # (N, H, K) [rad]
    feet = [layout(k).index(Keypoint.LEFT_FOOT), layout(k).index(Keypoint.RIGHT_FOOT)]
    assert data[..., feet].max() < np.radians(0.5)
    rng = np.random.default_rng(0)
    clipped = rng.choice([-1.0, 1.0], size=(64, cfg.horizon, ds.layout.dim))  # the corners
    pred = turns(action_norm.unnormalize(clipped))
    assert pred[..., feet].max() < np.radians(1.0)
    assert np.all(pred.max(axis=(0, 1)) <= data.max(axis=(0, 1)) + np.radians(2.0))


def test_lerobot_v3_export_reads_back_to_the_spec(recording, tmp_path):
    report = real_export(recording, tmp_path / "store", lerobot=str(tmp_path / "lerobot"))
    root = tmp_path / "lerobot"
    assert report["lerobot"] == str(root)
    info = json.loads((root / "meta/info.json").read_text())
    for key in (
        "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
        "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
        "data_path", "video_path", "features",
    ):  # fmt: skip
        assert key in info, key
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    store = Store(tmp_path / "store")
    n = len(store)
    assert info["total_frames"] == n and info["total_episodes"] == 1 and info["total_tasks"] == 1
    feats = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key]["shape"] == [1]
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [15],
        "names": feats["observation.state"]["names"],
    }
    assert feats["action"]["dtype"] == "float32" and feats["action"]["shape"] == [5 * 7 + 2]
    assert len(feats["action"]["names"]) == 37

    data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0))
    assert data.num_rows == n
    for key, ft in feats.items():
        if ft["dtype"] == "video":
            continue
        kind = data.schema.field(key).type
        if ft["shape"] == [1]:
            assert kind == pa.from_numpy_dtype(np.dtype(ft["dtype"])), key
        else:
            assert kind.list_size == ft["shape"][0], key
            assert kind.value_type == pa.from_numpy_dtype(np.dtype(ft["dtype"])), key
    assert np.allclose(
        np.asarray(data.column("observation.state").to_pylist()), store.all("q_low"), atol=1e-6
    )
    assert np.allclose(
        np.diff(np.asarray(data.column("timestamp").to_pylist())), 0.1, atol=1e-5
    )  # the grid, as LeRobot's timestamp-sync check wants it
    assert data.column("index").to_pylist() == list(range(n))

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    (ep,) = episodes
    assert ep["length"] == n and (ep["dataset_from_index"], ep["dataset_to_index"]) == (0, n)
    assert ep["tasks"] == ["pick_place"]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "pick_place"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    stats = json.loads((root / "meta/stats.json").read_text())
    for key in feats:
        assert set(stats[key]) == {"min", "max", "mean", "std", "count"}, key
    assert np.asarray(stats["observation.images.left_wrist"]["mean"]).shape == (3, 1, 1)
    assert np.allclose(stats["observation.state"]["mean"], store.all("q_low").mean(axis=0))

    for side in ("left", "right"):
        key = f"observation.images.{side}_wrist"
        assert feats[key]["dtype"] == "video" and feats[key]["shape"] == [32, 32, 3]
        assert ep[f"videos/{key}/from_timestamp"] == 0.0
        assert ep[f"videos/{key}/to_timestamp"] == pytest.approx(n / 10)
        video = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
        cap = cv2.VideoCapture(str(video))
        frames = []
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
        cap.release()
        assert len(frames) == n and frames[0].shape == (32, 32, 3)
        # The video holds the stored images (MPEG-4 is lossy: a mean error bound).
        stored = store.all(f"img_{side}")[n // 2]
        decoded = cv2.cvtColor(frames[n // 2], cv2.COLOR_BGR2RGB).astype(float)
        assert np.abs(decoded - stored).mean() < 20
