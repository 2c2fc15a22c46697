"""REST status service on a real router, real Zenoh sessions and real HTTP (uvicorn)."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import pytest
import uvicorn

from common.bus import Bus
from common.messages import JointCommand, now_ns
from common.topics import JOINT_COMMAND, recorder_control_key
from services.status import Monitor, StatusConfig, create_app
from tests.conftest import free_port

import numpy as np


def get(url: str, token: str | None = None, method: str = "GET") -> tuple[int, dict]:
    req = urllib.request.Request(url, method=method, headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def wait_for(pred, timeout_s: float, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(period_s)


@pytest.fixture
def status_server(bus_config):
    """Start a status service; yields a function (config overrides) → base URL."""
    servers = []

    def start(**overrides) -> str:
        port = free_port()
        cfg = StatusConfig(bus=bus_config, port=port, **overrides)
        monitor = Monitor(cfg)
        server = uvicorn.Server(uvicorn.Config(create_app(monitor), host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        servers.append((server, thread, monitor))  # stopped in teardown even if the start fails
        assert wait_for(lambda: server.started, 10), "uvicorn did not start"
        return f"http://127.0.0.1:{port}"

    yield start
    for server, thread, monitor in servers:
        server.should_exit = True
        thread.join(5)
        monitor.close()


def test_health_docs_and_404(status_server):
    base = status_server(expected=("retarget",))
    code, body = get(f"{base}/health")
    assert code == 200 and body["status"] == "ok"
    code, body = get(f"{base}/openapi.json")
    assert code == 200 and {"/status", "/services/{name}", "/topics", "/health"} <= set(body["paths"])
    with urllib.request.urlopen(f"{base}/docs", timeout=5) as resp:
        assert resp.status == 200
    code, body = get(f"{base}/services/nope")
    assert code == 404 and "retarget" in body["detail"] and "status" in body["detail"]


def test_service_up_stale_down(status_server, bus_config):
    base = status_server(expected=("retarget",), inputs=("retarget:keypoints",), stale_after_s=1.0)
    code, body = get(f"{base}/services/retarget")
    assert code == 200 and not body["up"] and "never seen" in " ".join(body["why"])

    bus = Bus(bus_config, "retarget")
    bus.heartbeat("running", force=True, rates_hz={"reference": 90.0}, errors={"ShapeError": 2},
                  last_error="bad frame")
    body = wait_for(lambda: (b := get(f"{base}/services/retarget")[1])["up"] and b["heartbeats"] and b, 5)
    assert body and body["state"] == "running" and body["rates_hz"] == {"reference": 90.0}
    assert body["errors"]["ShapeError"] == 2 and body["last_error"] == "bad frame"
    assert body["stale_inputs"] == ["keypoints"], "keypoints were never published"
    assert body["heartbeat_age_s"] < 1.0 and not body["stale"]

    # Token alive, heartbeat stops (a hung main loop): stale, with why.
    body = wait_for(lambda: (b := get(f"{base}/services/retarget")[1])["stale"] and b, 5)
    assert body and body["up"] and any("heartbeat" in w for w in body["why"])

    # Session closed: liveliness token gone → down.
    t0 = time.monotonic()
    bus.close()
    body = wait_for(lambda: not (b := get(f"{base}/services/retarget")[1])["up"] and b, 5)
    assert body and time.monotonic() - t0 < 2.0
    assert any("liveliness token gone" in w for w in body["why"])
    code, whole = get(f"{base}/status")
    assert code == 200 and not whole["ok"] and set(whole["services"]) == {"retarget", "status"}


def test_topics_rates(status_server, bus_config):
    base = status_server()
    with Bus(bus_config, "controller") as bus:
        pub = bus.publisher(JOINT_COMMAND)
        z = np.zeros(29)
        for _ in range(40):
            pub.put(JointCommand(stamp_ns=now_ns(), q_des=z, kp=z, kd=z))
            time.sleep(0.01)
        key = bus.key(JOINT_COMMAND)
        topics = wait_for(lambda: (t := get(f"{base}/topics")[1]["topics"]).get(key, {}).get("count", 0) >= 40 and t, 5)
    assert topics, "the joint command key was never observed"
    assert topics[key]["topic"] == "joint_command" and topics[key]["rate_hz"] > 5


def test_control_needs_token(status_server, bus_config):
    base = status_server(token="s3cret", recorder_timeout_s=1.0)
    assert get(f"{base}/recording/start", method="POST")[0] == 401
    assert get(f"{base}/recording/start", token="wrong", method="POST")[0] == 401
    assert get(f"{base}/recording/start", token="s3cret", method="POST")[0] == 503  # no recorder yet

    seen = []
    with Bus(bus_config, "recorder") as bus:
        def answer(query):
            seen.append(str(query.parameters))
            query.reply(query.key_expr, json.dumps({"ok": True, "cmd": "start"}).encode())
        qbl = bus.session.declare_queryable(recorder_control_key(bus_config.robot_id), answer)
        code, body = get(f"{base}/recording/start", token="s3cret", method="POST")
        qbl.undeclare()
    assert code == 200 and body["replies"] == [{"ok": True, "cmd": "start"}]
    assert "cmd=start" in seen[0]


def test_read_only_without_token(status_server, monkeypatch):
    monkeypatch.delenv("BIFROST_STATUS_TOKEN", raising=False)
    base = status_server()
    code, body = get(f"{base}/recording/stop", token="anything", method="POST")
    assert code == 403 and "BIFROST_STATUS_TOKEN" in body["detail"]
