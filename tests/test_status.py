"""REST status service on a real router, real Zenoh sessions and real HTTP (uvicorn)."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import uvicorn

from benchmarks.harness import free_port
from common.bus import Bus, open_session
from common.messages import JointCommand, encode, now_ns
from common.topics import JOINT_COMMAND, recorder_control_key
from services.status import Monitor, StatusConfig, create_app


def get(url: str, token: str | None = None, method: str = "GET") -> tuple[int, dict]:
    req = urllib.request.Request(
        url, method=method, headers={"Authorization": f"Bearer {token}"} if token else {}
    )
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
        server = uvicorn.Server(
            uvicorn.Config(create_app(monitor), host="127.0.0.1", port=port, log_level="warning")
        )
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
    assert code == 200 and {"/status", "/services/{name}", "/topics", "/health"} <= set(
        body["paths"]
    )
    with urllib.request.urlopen(f"{base}/docs", timeout=5) as resp:
        assert resp.status == 200
    code, body = get(f"{base}/services/nope")
    assert code == 404 and "retarget" in body["detail"] and "status" in body["detail"]


def test_service_up_stale_down(status_server, bus_config):
    base = status_server(expected=("retarget",), inputs=("retarget:keypoints",), stale_after_s=1.0)
    code, body = get(f"{base}/services/retarget")
    assert code == 200 and not body["up"] and "never seen" in " ".join(body["why"])

    bus = Bus(bus_config, "retarget")
    bus.heartbeat(
        "running",
        force=True,
        rates_hz={"reference": 90.0},
        errors={"ShapeError": 2},
        last_error="bad frame",
    )
    body = wait_for(
        lambda: (b := get(f"{base}/services/retarget")[1])["up"] and b["heartbeats"] and b, 5
    )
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
        topics = wait_for(
            lambda: (
                (t := get(f"{base}/topics")[1]["topics"]).get(key, {}).get("count", 0) >= 40 and t
            ),
            5,
        )
    assert topics, "the joint command key was never observed"
    assert topics[key]["topic"] == "joint_command" and topics[key]["rate_hz"] > 5


def test_control_needs_token(status_server, bus_config):
    base = status_server(token="s3cret", recorder_timeout_s=1.0)
    assert get(f"{base}/recording/start", method="POST")[0] == 401
    assert get(f"{base}/recording/start", token="wrong", method="POST")[0] == 401
    assert (
        get(f"{base}/recording/start", token="s3cret", method="POST")[0] == 503
    )  # no recorder yet

    seen = []
    with Bus(bus_config, "recorder") as bus:

        def answer(query):
            cmd = json.loads(query.payload.to_string())
            seen.append(cmd)
            ok = cmd["cmd"] == "start"
            doc = {"ok": True, "episode": "e1"} if ok else {"ok": False, "error": "no episode"}
            query.reply(query.key_expr, json.dumps(doc).encode())

        qbl = bus.session.declare_queryable(recorder_control_key(bus_config.robot_id), answer)
        code, body = get(f"{base}/recording/start?task=pick", token="s3cret", method="POST")
        refused = get(f"{base}/recording/stop", token="s3cret", method="POST")
        qbl.undeclare()
    assert code == 200 and body["reply"] == {"ok": True, "episode": "e1"}
    assert seen[0] == {"cmd": "start", "task": "pick"} and seen[1] == {"cmd": "stop"}
    assert refused[0] == 409 and "no episode" in refused[1]["detail"]


def test_read_only_without_token(status_server, monkeypatch):
    monkeypatch.delenv("BIFROST_STATUS_TOKEN", raising=False)
    base = status_server()
    code, body = get(f"{base}/recording/stop", token="anything", method="POST")
    assert code == 403 and "BIFROST_STATUS_TOKEN" in body["detail"]


def robot_doc(base: str, pred, timeout_s: float = 5.0) -> dict:
    """Poll /status until ``pred(doc)`` holds; returns the last document either way."""
    doc = {}

    def check():
        nonlocal doc
        doc = get(f"{base}/status")[1]
        return pred(doc)

    wait_for(check, timeout_s)
    return doc


def test_robot_not_ok_for_controller_mode_estop_standby_and_damping(status_server, bus_config):
    from bifrost_cli.cli import format_status

    base = status_server(expected=("robot", "controller"), inputs=())
    with Bus(bus_config, "robot") as robot, Bus(bus_config, "controller") as ctrl:

        def beat(ctrl_state="active", ctrl_info=None, **robot_info):
            ctrl.heartbeat(ctrl_state, force=True, info={"estop": False, **(ctrl_info or {})})
            robot.heartbeat(
                "running",
                force=True,
                info={
                    "estop": False,
                    "standby": False,
                    "damping": False,
                    "guard_rejected": 0,
                    **robot_info,
                },
            )

        beat()
        doc = robot_doc(base, lambda d: d["ok"])
        assert doc["ok"] and doc["robot"]["ok"] and doc["robot"]["controller_state"] == "active"
        assert format_status(doc).splitlines()[-1] == "robot test: all ok"

        beat("ramp")
        doc = robot_doc(base, lambda d: d["robot"]["controller_state"] == "ramp")
        assert doc["ok"] and doc["robot"]["notes"] == ["controller ramping in"]

        for mode in ("hold", "damping"):
            beat(mode)
            doc = robot_doc(base, lambda d, m=mode: d["robot"]["controller_state"] == m)
            assert not doc["ok"] and doc["robot"]["why"] == [f"controller in {mode}"]
            assert doc["services"]["controller"]["why"] == [f"controller in {mode}"]
            assert not doc["services"]["controller"]["ok"] and doc["services"]["robot"]["ok"]
            assert (
                format_status(doc).splitlines()[-1] == f"robot test: NOT ok (controller in {mode})"
            )

        beat(
            "damping", estop=True, damping=True
        )  # the bridge damps while e-stopped: that is the e-stop
        doc = robot_doc(base, lambda d: d["robot"]["estop"])
        assert not any("damping on its own" in w for w in doc["robot"]["why"])
        assert not doc["ok"] and doc["robot"]["estop_by"] == ["robot bridge"]
        assert any(
            w.startswith("e-stop latched (robot bridge)") for w in doc["services"]["robot"]["why"]
        )
        last = format_status(doc).splitlines()[-1]
        assert last.startswith(
            "robot test: NOT ok (controller in damping; e-stop latched (robot bridge)"
        )
        assert "e-stop LATCHED (robot bridge)" in format_status(doc)

        beat("damping", ctrl_info={"estop": True})
        doc = robot_doc(base, lambda d: d["robot"]["estop_by"] == ["controller"])
        assert not doc["ok"] and any(
            "e-stop latched (controller)" in w for w in doc["services"]["controller"]["why"]
        )

        beat("hold", standby=True)
        doc = robot_doc(base, lambda d: d["robot"]["standby"])
        assert "controller commands stopped; standby holding the robot" in doc["robot"]["why"]
        assert (
            "controller commands stopped; standby holding the robot"
            in doc["services"]["robot"]["why"]
        )

        beat("damping", damping=True)
        doc = robot_doc(base, lambda d: d["robot"]["damping"])
        assert any("robot bridge damping on its own" in w for w in doc["robot"]["why"])

        beat()
        doc = robot_doc(base, lambda d: d["ok"])
        assert doc["ok"] and doc["robot"]["why"] == []


def test_guard_rejections_make_the_robot_not_ok_while_they_rise(status_server, bus_config):
    from bifrost_cli.cli import format_status

    base = status_server(expected=("robot",), inputs=(), guard_window_s=1.0)
    with Bus(bus_config, "robot") as robot:

        def beat(errors: dict, rejected: int):
            robot.heartbeat(
                "running",
                force=True,
                errors=errors,
                info={
                    "guard_rejected": rejected,
                    "guard_clamped": 4,
                    "guard_clamps": "q_limit=4,kp=0,kd=0,step=0",
                    "estop": False,
                    "standby": False,
                    "damping": False,
                },
            )

        def seen(d: dict) -> bool:  # its heartbeat and its liveliness token (two callbacks)
            robot = d["services"].get("robot", {})
            return bool(robot.get("heartbeats") and robot.get("up"))

        beat({}, 0)
        assert robot_doc(base, seen)["ok"]
        beat({"guard_stale": 3, "guard_foreign": 2}, 5)
        doc = robot_doc(base, lambda d: d["robot"]["guard"]["rejected"] == 5)
        assert not doc["ok"]
        assert doc["robot"]["why"] == [
            "robot bridge rejected 5 commands in the last 1 s: foreign=2, stale=3"
        ]
        assert doc["robot"]["guard"]["by_reason"] == {"stale": 3, "foreign": 2}
        assert doc["robot"]["guard"]["clamped"] == 4
        assert (
            "guard rejected 5 (5 in the last 1 s: foreign=2, stale=3), clamped 4"
            in format_status(doc)
        )
        # No new rejections: after the window the old totals no longer make the robot not ok.
        doc = robot_doc(
            base, lambda d: (beat({"guard_stale": 3, "guard_foreign": 2}, 5) or True) and d["ok"]
        )
        assert (
            doc["ok"]
            and doc["robot"]["guard"]["rejected"] == 5
            and doc["robot"]["guard"]["recent_rejected"] == 0
        )


def command(i: int) -> JointCommand:
    z = np.zeros(29)
    return JointCommand(stamp_ns=now_ns(), q_des=z + 0.001 * i, kp=z, kd=z)


def raw_sender(session, key: str, source: str, first_seq: int, msg=None):
    """Publish ``msg`` (a JointCommand) with a chosen source and seq on a bare session (as a replay
    does)."""
    pub, seqs = session.declare_publisher(key), iter(range(first_seq, 10**9))
    return lambda: pub.put(encode(msg or command(1), seq=next(seqs), source=source))


def test_second_publisher_on_a_control_key(status_server, bus_config):
    from bifrost_cli.cli import format_status

    base = status_server(
        expected=("controller", "robot"), inputs=("robot:joint_command",), publisher_window_s=1.0
    )
    key = JOINT_COMMAND.key(bus_config.robot_id)
    with Bus(bus_config, "controller") as ctrl, Bus(bus_config, "robot") as robot:
        live = ctrl.publisher(JOINT_COMMAND)

        def tick(*senders):
            live.put(command(0))
            for send in senders:
                send()
            ctrl.heartbeat("active", force=True, period_s=0.2)
            robot.heartbeat("running", period_s=0.2)
            time.sleep(0.02)

        doc = robot_doc(
            base, lambda d: (tick() or True) and d["ok"] and key in d["robot"]["control_keys"]
        )
        assert doc["ok"] and list(doc["robot"]["control_keys"][key]["sources"]) == ["controller"]

        # Garbage on the key is counted; it names no sender, so it is no second publisher.
        session = open_session(bus_config)
        try:
            session.put(key, b"\x00not msgpack")
            session.put(key, b"\x91" * 50_000 + b"\xc0")  # 50,000-deep nesting
            doc = robot_doc(
                base,
                lambda d: (
                    (tick() or True) and d["robot"]["control_keys"][key]["decode_errors"] == 2
                ),
            )
        finally:
            session.close()
        assert doc["robot"]["control_keys"][key]["decode_errors"] == 2 and doc["ok"]

        # A second sender under its own name.
        session = open_session(bus_config)
        try:
            intruder = raw_sender(session, key, "replay", 1)
            doc = robot_doc(base, lambda d: (tick(intruder) or True) and not d["ok"])
        finally:
            session.close()
        sources = doc["robot"]["control_keys"][key]["sources"]
        assert set(sources) == {"controller", "replay"}
        assert not doc["ok"] and doc["robot"]["why"][0].startswith(
            f"second publisher on {key}: sources 'controller'"
        )
        assert any(
            w.startswith(f"second publisher on {key}") for w in doc["services"]["robot"]["why"]
        )
        assert f"second publisher on {key}" in format_status(doc).splitlines()[-1]

        # Once it stops, the window empties and the robot is ok again.
        doc = robot_doc(base, lambda d: (tick() or True) and d["ok"])
        assert doc["ok"], doc["robot"]["why"]

        # A second sender that borrows the live one's name: its seq interleaves with the live one's.
        session = open_session(bus_config)
        try:
            impostor = raw_sender(session, key, "controller", 100_000)
            doc = robot_doc(base, lambda d: (tick(impostor) or True) and not d["ok"])
        finally:
            session.close()
        why = doc["robot"]["control_keys"][key]["why"]
        assert why.startswith(
            f"second publisher on {key}: source 'controller' sends interleaved seq"
        ), why
        assert list(doc["robot"]["control_keys"][key]["sources"]) == ["controller"]


def test_second_keypoint_stream_is_named(status_server, bus_config):
    """A replay's keypoints beside the live capture's: retarget would interleave old and new
    references."""
    from common.messages import KeypointFrame
    from common.topics import KEYPOINTS

    base = status_server(
        expected=("retarget",), inputs=("retarget:keypoints",), publisher_window_s=1.0
    )
    key = KEYPOINTS.key(bus_config.robot_id)
    frame = KeypointFrame(
        stamp_ns=now_ns(),
        pos_m=np.zeros((5, 3)),
        quat=np.tile([1.0, 0, 0, 0], (5, 1)),
        valid=np.ones(5, bool),
    )
    session = open_session(bus_config)
    try:
        with Bus(bus_config, "retarget") as retarget:
            live = raw_sender(session, key, "capture", 1, frame)
            replayed = raw_sender(
                session, key, "capture", 5_000, frame
            )  # the recording's seq, same name

            def tick(*senders):
                for send in (live, *senders):
                    send()
                retarget.heartbeat("running", period_s=0.2)
                time.sleep(0.01)

            assert robot_doc(
                base, lambda d: (tick() or True) and d["ok"] and key in d["robot"]["control_keys"]
            )["ok"]
            doc = robot_doc(base, lambda d: (tick(replayed) or True) and not d["ok"])
    finally:
        session.close()
    why = f"second publisher on {key}: source 'capture' sends interleaved seq"
    assert doc["robot"]["why"][0].startswith(why) and doc["services"]["retarget"]["why"][
        0
    ].startswith(why)
