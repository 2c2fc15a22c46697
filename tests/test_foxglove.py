"""Foxglove export: a real recording in, each exported message valid against the schemas."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from benchmarks.harness import router
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.g1 import K7
from common.messages import CameraFrame, GripperState, KeypointFrame, Reference, now_ns
from common.recording import recorder_command
from common.topics import GRIPPER, KEYPOINTS, REFERENCE, ROBOT_STATE, WRIST_CAMERA
from services.capture.demonstrator import Demonstrator
from services.recorder.background import RecorderThread
from services.recorder.foxglove import (
    FOXGLOVE_SCHEMAS,
    FOXGLOVE_SCHEMAS_VERSION,
    FoxgloveConfig,
    export,
)
from services.recorder.service import RecorderConfig
from services.robot.mujoco_sim import MujocoSimRobot
from world.g1_sim import SimConfig
from world.tasks import make_task
from world.tasks.pick_place import BREAD

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS_JS = ROOT / "node_modules" / "@foxglove" / "schemas"


@pytest.fixture(scope="module")
def published_schemas() -> dict[str, dict]:
    """The JSON schemas of the @foxglove/schemas npm package (installed with npm if absent)."""
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    if not SCHEMAS_JS.is_dir():
        subprocess.run(
            ["npm", "install", "--no-audit", "--no-fund"],
            cwd=ROOT,
            check=True,
            timeout=300,
            capture_output=True,
        )
    out = subprocess.run(
        [
            "node",
            "-e",
            "const s = require('@foxglove/schemas/jsonschema');"
            "const v = require('@foxglove/schemas/package.json').version;"
            "process.stdout.write(JSON.stringify({version: v, FrameTransforms: s.FrameTransforms,"
            " CompressedImage: s.CompressedImage, SceneUpdate: s.SceneUpdate}))",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    doc = json.loads(out.stdout)
    return {
        "version": doc["version"],
        "foxglove.FrameTransforms": doc["FrameTransforms"],
        "foxglove.CompressedImage": doc["CompressedImage"],
        "foxglove.SceneUpdate": doc["SceneUpdate"],
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A recording from the real recorder: K7 keypoints (one frame with a lost TCP), references,
    gripper, images.

    Module-scoped (the tests only read it), so it opens its own loopback router.
    """
    with router() as endpoint:
        cfg = BusConfig(robot_id="test", connect=(endpoint,))
        out = tmp_path_factory.mktemp("rec")
        demo = Demonstrator(7)
        img = cv2.imencode(".jpg", np.full((224, 224, 3), 128, np.uint8))[1].tobytes()
        with (
            RecorderThread(
                RecorderConfig(bus=cfg, out_dir=str(out), autostart=True, layout="K7")
            ) as rt,
            Bus(cfg, "capture") as bus,
        ):
            kp, ref = bus.publisher(KEYPOINTS), bus.publisher(REFERENCE)
            grip, cam = bus.publisher(GRIPPER), bus.publisher(WRIST_CAMERA, side="left")
            joints = np.zeros(29)
            for i in range(30):
                pose = demo.pose_at(2.0 + i / 90)
                valid = np.ones(7, bool)
                valid[4] = i != 10
                t = now_ns()
                kp.put(KeypointFrame(stamp_ns=t, pos_m=pose.pos_m, quat=pose.quat, valid=valid))
                joints[18] = 0.3 + 0.01 * i  # left elbow bends
                ref.put(
                    Reference(
                        stamp_ns=t,
                        root_pos_m=np.array([0.1, 0, 0.79]),
                        root_quat=np.array([1, 0, 0, 0]),
                        joint_pos=joints,
                        residual_m=np.zeros(7),
                    )
                )
                grip.put(
                    GripperState(stamp_ns=t, width_m=pose.grip_m, valid=np.array([True, i != 5]))
                )
                if i % 3 == 0:
                    cam.put(CameraFrame(stamp_ns=t, side="left", data=img))
                time.sleep(1 / 90)
            deadline = time.monotonic() + 5
            while rt.recorder.written < 100 and time.monotonic() < deadline:
                time.sleep(0.01)
    (path,) = rt.files
    return path


def read_export(path: Path) -> list[tuple[str, str, bytes, dict]]:
    """(topic, schema name, schema data, message) of every message, read with the mcap package's
    reader."""
    out = []
    with open(path, "rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            assert schema is not None, f"channel {ch.topic} has no schema"
            out.append((ch.topic, schema.name, schema.data, json.loads(msg.data)))
    return out


def test_embedded_schemas_are_the_published_ones(published_schemas):
    assert FOXGLOVE_SCHEMAS_VERSION == published_schemas["version"]
    for name, schema in FOXGLOVE_SCHEMAS.items():
        assert schema == published_schemas[name], name


def test_export_validates_against_the_published_schemas(recording, published_schemas, tmp_path):
    out = tmp_path / "fox.mcap"
    result = export(FoxgloveConfig(input=str(recording), output=str(out), progress=False))
    assert result.written == {
        "/capture/keypoints": 30,
        "/retarget/reference": 30,
        "/capture/gripper": 30,
        "/capture/camera/left": 10,
    }
    rows = read_export(out)
    validators = {
        name: jsonschema.Draft202012Validator(published_schemas[name])
        for name in ("foxglove.FrameTransforms", "foxglove.CompressedImage")
    }
    for v in validators.values():
        v.check_schema(v.schema)
    seen = set()
    for _topic, schema_name, schema_data, doc in rows:
        if schema_name in validators:
            assert (
                json.loads(schema_data) == published_schemas[schema_name]
            )  # the file carries the schema
            validators[schema_name].validate(doc)
            seen.add(schema_name)
    assert seen == set(validators)

    kps = [d for t, _, _, d in rows if t == "/capture/keypoints"]
    assert [len(d["transforms"]) for d in kps].count(6) == 1  # the frame with the lost right TCP
    assert {tf["child_frame_id"] for tf in kps[0]["transforms"]} == {f"human/{k.value}" for k in K7}
    images = [d for t, _, _, d in rows if t == "/capture/camera/left"]
    assert images[0]["format"] == "jpeg" and base64.b64decode(images[0]["data"])[:2] == b"\xff\xd8"
    assert images[0]["frame_id"] == "left_wrist_camera"
    robot = [d for t, _, _, d in rows if t == "/retarget/reference"]
    children = {tf["child_frame_id"] for tf in robot[0]["transforms"]}
    assert {"g1/pelvis", "g1/torso_link", "g1/left_elbow_link", "g1/kp/left_tcp"} <= children
    assert len(children) == 30 + 7


def test_robot_links_follow_the_reference_kinematics(recording, tmp_path):
    from common.kinematics import G1Kinematics

    out = tmp_path / "fox.mcap"
    export(FoxgloveConfig(input=str(recording), output=str(out), progress=False, robot_every=10))
    robot = [d for t, _, _, d in read_export(out) if t == "/retarget/reference"]
    assert len(robot) == 3  # every 10th of 30
    kin = G1Kinematics()
    joints = np.zeros(29)
    joints[18] = 0.3 + 0.01 * 10  # the 11th reference
    q = kin.configuration(joints, (0.1, 0.0, 0.79))
    want = kin.keypoint_poses(q, K7)
    got = {tf["child_frame_id"]: tf for tf in robot[1]["transforms"]}
    for k, pose in zip(K7, want, strict=True):
        tr = got[f"g1/kp/{k.value}"]["translation"]
        np.testing.assert_allclose([tr["x"], tr["y"], tr["z"]], pose[:3, 3], atol=1e-9)
    pelvis = got["g1/pelvis"]
    assert (pelvis["translation"]["x"], pelvis["rotation"]["w"]) == pytest.approx((0.1, 1.0))


def test_cli_reads_back_with_the_independent_reader(recording, tmp_path):
    out = tmp_path / "cli.mcap"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.recorder.foxglove",
            str(recording),
            str(out),
            "--no-robot",
            "--compression",
            "none",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "wrote 70 messages" in run.stdout and "export" in run.stderr  # tqdm bar on stderr
    js = subprocess.run(
        ["node", str(ROOT / "tests/js/read_mcap.cjs"), str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    doc = json.loads(js.stdout)
    assert doc["error"] is None and doc["done"]
    assert {m["encoding"] for m in doc["messages"]} == {"json"}
    assert any(m["name"] == "bifrost.episode" for m in doc["metadata"])
    with pytest.raises(ConfigError, match="does not exist"):
        FoxgloveConfig(input=str(tmp_path / "nope.mcap"), output=str(out))
    with pytest.raises(ConfigError, match="valid: zstd, lz4, none"):
        FoxgloveConfig(input=str(recording), output=str(out), compression="bz2")


def test_scene_shows_the_task_world_where_the_physics_moves_it(
    bus_config, published_schemas, tmp_path
):
    """The simulated G1 in pick_place seed 3 (the seed from the episode metadata), the bread
    lifted 15 cm and let fall onto the table: the exported entities are where MuJoCo had each
    body when the state was recorded."""
    seed, lift_m = 3, 0.15
    instance = make_task("pick_place").sample(seed)
    bread_at: dict[int, np.ndarray] = {}  # stamp → the bread's position (its free joint's) [m]
    with (
        MujocoSimRobot(SimConfig(task="pick_place", task_seed=seed)) as robot,
        RecorderThread(RecorderConfig(bus=bus_config, out_dir=str(tmp_path))) as rt,
        Bus(bus_config, "robot") as bus,
    ):
        m, d = robot.model, robot.data
        assert m is not None and d is not None  # connected
        bread = m.body("bread")
        adr = m.jnt_qposadr[bread.jntadr[0]]
        d.qpos[adr + 2] += lift_m
        recorder_command(bus.session, bus_config.robot_id, "start", task="pick_place", seed=seed)
        pub = bus.publisher(ROBOT_STATE)
        for _ in range(60):  # 0.6 s: the fall takes ~0.18 s, then it rests
            robot.advance(0.01)
            state = robot.read_state()
            assert state.sim_qpos is not None
            bread_at[state.stamp_ns] = state.sim_qpos[adr : adr + 3]
            pub.put(state)
            time.sleep(0.002)
        deadline = time.monotonic() + 5
        while rt.recorder.written < 60 and time.monotonic() < deadline:
            time.sleep(0.01)
        recorder_command(bus.session, bus_config.robot_id, "stop")
    (path,) = rt.files
    out = tmp_path / "fox.mcap"
    result = export(
        FoxgloveConfig(input=str(path), output=str(out), progress=False, robot=False, scene_hz=1000)
    )
    assert result.written == {"/world/scene": 60} and result.errors == {}
    validator = jsonschema.Draft202012Validator(published_schemas["foxglove.SceneUpdate"])
    scenes = []
    for topic, schema_name, schema_data, doc in read_export(out):
        assert topic == "/world/scene" and schema_name == "foxglove.SceneUpdate"
        assert json.loads(schema_data) == published_schemas["foxglove.SceneUpdate"]
        validator.validate(doc)
        scenes.append({e["id"]: e for e in doc["entities"]})
    assert set(scenes[0]) == {"table", "plate", "bread", "apple", "cup", "banana", "juice"}
    z = []
    for scene in scenes:
        (cube,) = scene["bread"]["cubes"]
        stamp = scene["bread"]["timestamp"]
        want = bread_at[stamp["sec"] * 1_000_000_000 + stamp["nsec"]]
        assert [cube["pose"]["position"][k] for k in "xyz"] == pytest.approx(want, abs=1e-9)
        z.append(cube["pose"]["position"]["z"])
    rest = instance.placement("bread").pos_m[2]
    assert z[0] > rest + 0.9 * lift_m and z[-1] == pytest.approx(rest, abs=0.005)
    full = dict(zip("xyz", 2 * np.asarray(BREAD.size_m), strict=True))  # half sizes doubled
    assert cube["size"] == pytest.approx(full)
    (plate,) = scenes[-1]["plate"]["cylinders"]  # seed 3's plate, where it stood throughout
    assert [plate["pose"]["position"][k] for k in "xyz"] == pytest.approx(
        instance.placement("plate").pos_m, abs=1e-6
    )
    assert scenes[0]["plate"]["cylinders"] == scenes[-1]["plate"]["cylinders"]
    assert len(scenes[0]["banana"]["cylinders"]) == 1 and len(scenes[0]["banana"]["spheres"]) == 2

    other = export(  # a model the states do not fit: counted, nothing drawn
        FoxgloveConfig(
            input=str(path),
            output=str(tmp_path / "other.mcap"),
            progress=False,
            robot=False,
            sim=SimConfig(task="pick_place", task_seed=seed, grippers=False),
        )
    )
    assert other.written == {} and other.errors == {"ConfigError": 60}
    assert "sim_qpos has" in other.first_error
