"""Operator view on a real bus, a real uvicorn server and a real websocket client."""

from __future__ import annotations

import json
import threading
import time
import urllib.request

import numpy as np
import pytest
import uvicorn
from websockets.sync.client import connect

from benchmarks.harness import free_port
from common.bus import Bus
from common.errors import ConfigError
from common.g1 import K5, K7
from common.messages import KeypointFrame, Reference, now_ns
from common.topics import KEYPOINTS, REFERENCE
from services.capture.demonstrator import Demonstrator
from services.capture.viewer import OperatorView, ViewerConfig, create_app, human_edges


@pytest.fixture
def served(bus_config):
    port = free_port()
    view = OperatorView(ViewerConfig(bus=bus_config, port=port, rate_hz=20, max_age_s=2.0))
    server = uvicorn.Server(
        uvicorn.Config(create_app(view), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        assert server.started
        yield view, f"127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(5)
        view.close()


def get(url: str):
    with urllib.request.urlopen(url, timeout=10) as r:
        body = r.read().decode()
    return json.loads(body) if body.startswith("{") else body


def test_human_and_robot_stream_to_the_browser(served, bus_config):
    view, host = served
    assert "<canvas" in get(f"http://{host}/") and "/ws" in get(f"http://{host}/")
    state = get(f"http://{host}/state")
    assert state["stale"] == {
        "keypoints": True,
        "reference": True,
    }  # nothing published yet: stale, not old data

    joints = np.zeros(29)
    joints[18] = 0.5  # left elbow
    pose = Demonstrator(5).pose_at(2.0)
    valid = np.array([True, True, True, True, False])
    with Bus(bus_config, "capture") as bus, connect(f"ws://{host}/ws", open_timeout=10) as ws:
        kp, ref = bus.publisher(KEYPOINTS), bus.publisher(REFERENCE)
        scene = json.loads(ws.recv(timeout=10))
        assert scene["type"] == "scene" and scene["keypoints"] == [k.value for k in K5]
        assert (
            len(scene["links"]) == 30 and len(scene["link_edges"]) == 29
        )  # a tree over the G1's bodies
        snap = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            kp.put(KeypointFrame(stamp_ns=now_ns(), pos_m=pose.pos_m, quat=pose.quat, valid=valid))
            ref.put(
                Reference(
                    stamp_ns=now_ns(),
                    root_pos_m=np.array([0.2, 0.0, 0.79]),
                    root_quat=np.array([1, 0, 0, 0]),
                    joint_pos=joints,
                    residual_m=np.full(5, 0.02),
                )
            )
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "state" and msg["human"] and msg["robot"]:
                snap = msg
                break
        assert snap is not None, "no live state reached the browser"
    np.testing.assert_allclose(snap["human"]["pos_m"], pose.pos_m, atol=1e-4)
    assert snap["human"]["valid"] == valid.tolist() and snap["robot"]["residual_m"] == [0.02] * 5
    want = view.robot.kin.keypoint_poses(
        view.robot.kin.configuration(joints, (0.2, 0.0, 0.79)), K7
    )[:, :3, 3]
    np.testing.assert_allclose(snap["robot"]["keypoints_m"], want, atol=1e-4)
    pelvis = snap["robot"]["links_m"][scene["links"].index("pelvis")]
    np.testing.assert_allclose(pelvis, [0.2, 0.0, 0.79], atol=1e-4)


def test_edges_and_config():
    k5 = [k.value for k in K5]
    assert len(human_edges(k5)) == 4
    assert len(human_edges([k.value for k in K7])) == 6  # pelvis-knee-foot on each side
    with pytest.raises(ConfigError, match="rate_hz"):
        ViewerConfig(rate_hz=0)


def test_page_script_parses(tmp_path):
    import re
    import shutil
    import subprocess

    from services.capture.viewer import PAGE

    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    found = re.search(r"<script>(.*)</script>", PAGE, re.S)
    assert found is not None
    script = found.group(1)
    path = tmp_path / "page.js"
    path.write_text(script)
    out = subprocess.run(["node", "--check", str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    # Run it against a stub DOM: one scene and one state through the websocket, three frames drawn.
    scene = {
        "type": "scene",
        "robot_id": "g1",
        "keypoints": [k.value for k in K5],
        "human_edges": human_edges([k.value for k in K5]),
        "links": ["pelvis", "a"],
        "link_edges": [[0, 1]],
        "robot_keypoints": [k.value for k in K7],
    }
    state = {
        "type": "state",
        "human": {
            "pos_m": [[0, 0, 0.9]] * 5,
            "valid": [True] * 4 + [False],
            "keypoints": scene["keypoints"],
            "age_s": 0.01,
        },
        "robot": {
            "root_pos_m": [0, 0, 0.8],
            "residual_m": [0.01] * 5,
            "converged": True,
            "age_s": 0.02,
            "links_m": [[0, 0, 0.8], [0, 0, 1.0]],
            "keypoints_m": [[0, 0, 0.5]] * 7,
        },
    }
    harness = """
const ctx = new Proxy({}, {get: () => () => {}, set: () => true});
const HUD = {textContent: "", className: ""};
global.document = {getElementById: id => id === "hud" ? HUD : {getContext: () => ctx, width: 0, height: 0}};
global.onmouseup = null; global.onmousemove = null;
global.innerWidth = 800; global.innerHeight = 600; global.location = {protocol: "http:", host: "x"};
global.addEventListener = () => {};
let frames = 0; global.requestAnimationFrame = f => { if (++frames < 3) setImmediate(f); };
global.WebSocket = class { constructor() { setImmediate(() => {
  this.onmessage({data: JSON.stringify(SCENE)}); this.onmessage({data: JSON.stringify(STATE)});
  setImmediate(() => { if (!HUD.textContent.includes("residual max 1.0 cm")) throw new Error(HUD.textContent);
                       console.log("ok"); }); }); } };
""".replace("SCENE", json.dumps(scene)).replace("STATE", json.dumps(state))
    path.write_text(harness + script)
    out = subprocess.run(["node", str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
