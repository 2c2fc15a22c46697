"""Operator view on a real bus, real MuJoCo scenes, viser's server and headless Chromium."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

from benchmarks.harness import free_port
from common.bus import Bus
from common.errors import ConfigError
from common.g1 import K5, K7, NUM_JOINTS
from common.messages import CameraFrame, KeypointFrame, Reference, RobotState, now_ns
from common.topics import KEYPOINTS, REFERENCE, ROBOT_CAMERA, ROBOT_STATE
from services.capture.demonstrator import Demonstrator
from services.capture.viewer import OperatorView, ViewerConfig, geom_mesh, human_edges, run
from world.g1_sim import SimConfig, SimScene

ROOT = Path(__file__).resolve().parents[1]
SIM = SimConfig(task="pick_place")
COLOURS = {"left": (220, 40, 40), "right": (40, 60, 220)}  # RGB of each wrist image


def test_edges_and_config():
    k5 = [k.value for k in K5]
    assert len(human_edges(k5)) == 4
    assert len(human_edges([k.value for k in K7])) == 6  # pelvis-knee-foot on each side
    with pytest.raises(ConfigError, match="rate_hz"):
        ViewerConfig(rate_hz=0)
    with pytest.raises(ConfigError, match="max_age_s"):
        ViewerConfig(max_age_s=0)


def test_geom_meshes_span_the_geoms():
    model = mujoco.MjModel.from_xml_string(
        """<mujoco><asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
        <worldbody><geom type="plane" size="1 1 1"/>
        <geom type="box" size="0.1 0.2 0.3"/><geom type="sphere" size="0.05"/>
        <geom type="capsule" size="0.02 0.1"/><geom type="cylinder" size="0.03 0.2"/>
        <geom type="ellipsoid" size="0.1 0.2 0.3"/><geom type="mesh" mesh="tet"/>
        </worldbody></mujoco>"""
    )
    assert geom_mesh(model, 0) is None  # the floor is the viewer's grid
    half_extents = {1: (0.1, 0.2, 0.3), 2: (0.05,) * 3, 3: (0.02, 0.02, 0.12), 4: (0.03, 0.03, 0.2)}
    half_extents[5] = (0.1, 0.2, 0.3)
    for g, half in half_extents.items():
        tri = geom_mesh(model, g)
        assert tri is not None
        verts, faces = tri
        assert faces.shape[1] == 3 and faces.max() < len(verts)
        np.testing.assert_allclose(np.abs(verts).max(axis=0), half, rtol=0.02, err_msg=f"geom {g}")
    tri = geom_mesh(model, 6)
    assert tri is not None
    verts, faces = tri
    assert len(verts) == model.mesh_vertnum[0] and len(faces) == model.mesh_facenum[0]


def _free_qpos(model) -> dict[str, int]:
    """qpos address of every free joint, by its body's name."""
    return {
        model.body(model.jnt_bodyid[j]).name: int(model.jnt_qposadr[j])
        for j in range(model.njnt)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
    }


def _state(qpos: np.ndarray | None, q: np.ndarray | None = None) -> RobotState:
    return RobotState(
        stamp_ns=now_ns(),
        q=np.zeros(NUM_JOINTS) if q is None else q,
        dq=np.zeros(NUM_JOINTS),
        tau=np.zeros(NUM_JOINTS),
        imu_quat=np.array([1.0, 0, 0, 0]),
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
        sim_qpos=qpos,
    )


def _frame(side: str, data: bytes | None = None) -> CameraFrame:
    img = np.zeros((224, 224, 3), np.uint8)
    img[:] = COLOURS[side][::-1]  # BGR for OpenCV
    if data is None:
        data = cv2.imencode(".jpg", img)[1].tobytes()
    return CameraFrame(stamp_ns=now_ns(), side=side, data=data)


def _until(predicate, timeout_s: float = 10.0, step=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    return predicate()


def test_view_poses_robot_and_objects_from_the_bus(bus_config):
    view = OperatorView(ViewerConfig(bus=bus_config, port=free_port(), sim=SIM, max_age_s=0.3))
    try:
        m = view.scene.model
        free = _free_qpos(m)
        bodies = {m.body(b).name: b for b in view.frames}
        assert {"pelvis", "table", "bread", "plate"} <= set(bodies)  # robot meshes and objects
        qpos = m.qpos0.copy()
        qpos[free["bread"] : free["bread"] + 3] = (0.6, -0.2, 1.1)  # lifted off the table
        qpos[free["pelvis"]] = 0.1
        joints = np.zeros(NUM_JOINTS)
        joints[18] = 0.5  # left elbow
        pose = Demonstrator(5).pose_at(2.0)
        valid = np.array([True, True, True, True, False])
        with Bus(bus_config, "robot") as bus:
            state, cams = bus.publisher(ROBOT_STATE), bus.publisher(ROBOT_CAMERA, side="left")
            kp, ref = bus.publisher(KEYPOINTS), bus.publisher(REFERENCE)

            def publish():
                state.put(_state(qpos))
                cams.put(_frame("left"))
                kp.put(
                    KeypointFrame(stamp_ns=now_ns(), pos_m=pose.pos_m, quat=pose.quat, valid=valid)
                )
                ref.put(
                    Reference(
                        stamp_ns=now_ns(),
                        root_pos_m=np.array([0.2, 0.0, 0.79]),
                        root_quat=np.array([1, 0, 0, 0]),
                        joint_pos=joints,
                        residual_m=np.full(5, 0.02),
                    )
                )

            assert _until(lambda: len(view.update()) == 4, step=publish)
            lines = view.update()
            assert set(lines) == {"keypoints", "reference", "robot_state", "left_camera"}, lines
            assert lines["keypoints"] == "lost: right_tcp"
            assert lines["reference"] == "SKR residual max 2.0 cm"
            np.testing.assert_allclose(view.frames[bodies["bread"]].position, (0.6, -0.2, 1.1))
            np.testing.assert_allclose(view.frames[bodies["pelvis"]].position[0], 0.1)
            assert view.human.visible and view.targets.visible
            np.testing.assert_allclose(view.human.points, pose.pos_m[valid], atol=1e-5)
            want = view.kin.keypoint_poses(view.kin.configuration(joints, (0.2, 0.0, 0.79)), K7)
            np.testing.assert_allclose(view.targets.points, want[:, :3, 3], atol=1e-5)
            np.testing.assert_allclose(
                view.image_handles["left"].image[100, 100], COLOURS["left"], atol=3
            )
            assert 'data-stream="right_camera" style="color:#d22">right camera: STALE' in (
                view.panel.content
            )

            # A real robot's state (no sim_qpos) poses the G1 from its joints; objects stay.
            elbow = bodies["left_elbow_link"]
            before = view.frames[elbow].wxyz.copy()
            state.put(_state(None, joints))

            def elbow_moved() -> bool:
                view.update()
                return not np.allclose(view.frames[elbow].wxyz, before)

            assert _until(elbow_moved)
            np.testing.assert_allclose(view.frames[bodies["bread"]].position, (0.6, -0.2, 1.1))

            # Another model's state and an image that does not decode: counted, nothing drawn.
            state.put(_state(qpos[:-1]))
            cams.put(_frame("left", data=b"not a jpeg"))
            _until(lambda: view.update() is not None and len(view.errors) == 2)
            assert view.errors == {"ConfigError": 1, "MessageError": 1}
            np.testing.assert_allclose(
                view.image_handles["left"].image[100, 100], COLOURS["left"], atol=3
            )

        # Nothing for longer than max_age_s: every stream stale, keypoints hidden, image dimmed.
        assert _until(lambda: view.update() == {}, timeout_s=5)
        assert not view.human.visible and not view.targets.visible
        assert view.panel.content.count("STALE") == 5
        np.testing.assert_allclose(
            view.image_handles["left"].image[100, 100], np.array(COLOURS["left"]) // 3, atol=2
        )
    finally:
        view.close()


class _Browser:
    """tests/js/browser.cjs: Debian's headless Chromium driven by playwright-core."""

    def __init__(self):
        node, chromium = shutil.which("node"), shutil.which("chromium") or "/usr/bin/chromium"
        ready = Path(chromium).exists() and (ROOT / "node_modules" / "playwright-core").is_dir()
        if node is None or not ready:
            why = (
                "needs node, Debian's chromium and playwright-core (npm ci; .ci/run installs them)"
            )
            if os.environ.get("CI"):
                pytest.fail(why)
            pytest.skip(why)
        self.proc = subprocess.Popen(
            [node, str(ROOT / "tests" / "js" / "browser.cjs"), chromium],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )

    def __call__(self, **cmd):
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        answer = json.loads(self.proc.stdout.readline() or '{"ok": false, "error": "exited"}')
        assert answer["ok"], answer
        return answer.get("value")

    def shot(self, path: Path) -> np.ndarray:
        self(op="shot", path=str(path))
        img = cv2.imread(str(path))
        assert img is not None, path
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(int)

    def settled(
        self, path: Path, cols: int, until=lambda img: True, timeout_s: float = 60.0
    ) -> np.ndarray:
        """A screenshot once the 3-D view (its first ``cols`` columns) stopped changing
        (viser fades the scene in; a pose update takes a few frames of software WebGL): two
        in a row that differ in < 50 px, the second satisfying ``until`` (a pose update that
        has not reached the page yet also looks settled)."""
        last = self.shot(path)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            time.sleep(0.5)
            img = self.shot(path)
            if int(_changed(img, last)[:, :cols].sum()) < 50 and until(img):
                return img
            last = img
        raise AssertionError(f"the page did not settle as expected in {timeout_s} s ({path.name})")

    def close(self):
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(30)


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pixels where two screenshots differ by more than 40 in some channel."""
    return np.abs(a - b).max(axis=2) > 40


STATUS = "document.getElementById('bifrost-status')?.innerText ?? ''"
IMAGES = """[...document.querySelectorAll('img')].filter(i => i.src.startsWith('blob:'))
  .map(i => { const r = i.getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })"""


@pytest.mark.slow
def test_operator_view_in_headless_chromium(bus_config, tmp_path):
    """A screenshot shows the G1, the task's objects and both wrist images; a stale stream is
    marked in the page."""
    browser = _Browser()
    port = free_port()
    stop = threading.Event()
    cfg = ViewerConfig(bus=bus_config, port=port, sim=SIM, max_age_s=1.0, rate_hz=20)
    server = threading.Thread(target=run, args=(cfg, stop), daemon=True)
    server.start()
    model = SimScene(SIM).model
    free = _free_qpos(model)
    qpos = model.qpos0.copy()
    sides = {"left", "right"}
    feeding = threading.Event()
    feeding.set()

    def feed():
        with Bus(bus_config, "robot") as bus:
            state = bus.publisher(ROBOT_STATE)
            cams = {s: bus.publisher(ROBOT_CAMERA, side=s) for s in ("left", "right")}
            while feeding.is_set():
                state.put(_state(qpos.copy()))
                for s in list(sides):
                    cams[s].put(_frame(s))
                time.sleep(0.05)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        up = _until(lambda: _get(f"http://127.0.0.1:{port}/"), timeout_s=60)
        assert up, "the viewer did not come up"
        browser(op="open", url=f"http://127.0.0.1:{port}/", width=1280, height=800)
        streams = ("robot state", "left camera", "right camera")
        status = _until(
            lambda: (
                (s := browser(op="eval", js=STATUS))
                and all(f"{n}: " in s and f"{n}: STALE" not in s for n in streams)
            ),
            30,
        )
        assert status, browser(op="eval", js=STATUS)
        boxes = _until(lambda: len(b := browser(op="eval", js=IMAGES)) == 2 and b, 30)
        assert boxes, browser(op="eval", js=IMAGES)
        canvas_w = int(min(x for x, *_ in boxes)) - 20  # the 3-D view left of the panel
        full = browser.settled(tmp_path / "full.png", canvas_w)
        boxes = browser(op="eval", js=IMAGES)  # where the panel's images are now
        for (x, y, w, h), side in zip(boxes, ("left", "right"), strict=True):
            region = full[int(y) + 10 : int(y + h) - 10, int(x) + 10 : int(x + w) - 10]
            np.testing.assert_allclose(region.mean(axis=(0, 1)), COLOURS[side], atol=25)

        def changed(name: str, body: str) -> int:
            """Pixels of the 3-D view that change when ``body`` is moved out of sight."""
            a = free[body]
            saved = qpos[a : a + 3].copy()

            def px(img: np.ndarray) -> int:
                return int(_changed(img, full)[:, :canvas_w].sum())

            qpos[a : a + 3] = (0.0, 300.0, 0.5)
            moved = browser.settled(tmp_path / f"{name}.png", canvas_w, until=lambda i: px(i) > 50)
            qpos[a : a + 3] = saved
            browser.settled(tmp_path / f"{name}_back.png", canvas_w, until=lambda i: px(i) < 50)
            return px(moved)

        robot_px = changed("no_robot", "pelvis")
        objects_px = {b: changed(f"no_{b}", b) for b in ("bread", "apple", "cup")}
        print(f"3-D view pixels changed: G1 {robot_px}, objects {objects_px}")
        assert robot_px > 3000, robot_px  # the G1's meshes cover that much of the view
        assert min(objects_px.values()) > 50, objects_px  # each object is drawn where it is

        # The left camera stops: marked stale in the page, its image dimmed; the right stays live.
        sides.discard("left")
        assert _until(lambda: "left camera: STALE" in browser(op="eval", js=STATUS), 15)
        assert "right camera: STALE" not in browser(op="eval", js=STATUS)
        classes = browser(
            op="eval",
            js="[...document.querySelectorAll('#bifrost-status .stream')]"
            ".map(e => [e.dataset.stream, e.className])",
        )
        assert dict(classes)["left_camera"] == "stream stale", classes
        assert dict(classes)["right_camera"] == "stream live", classes
        stale = browser.settled(tmp_path / "stale.png", canvas_w)
        means = [
            stale[int(y) + 10 : int(y + h) - 10, int(x) + 10 : int(x + w) - 10].mean(axis=(0, 1))
            for x, y, w, h in boxes
        ]
        np.testing.assert_allclose(means[0], np.array(COLOURS["left"]) // 3, atol=25)
        np.testing.assert_allclose(means[1], COLOURS["right"], atol=25)
    finally:
        feeding.clear()
        stop.set()
        browser.close()
        feeder.join(10)
        server.join(20)


def _get(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status == 200
    except OSError:
        return False
