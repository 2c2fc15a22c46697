"""The secured Zenoh profile (TLS, mTLS, user/password, deny-by-default ACL), least
privilege (each identity publishes only its own keys), and ``bifrost up sim --secure``.

Certificates and credentials come from ``deploy/make_certs.sh`` (openssl) into a temporary
directory; the router runs the committed ``deploy/zenoh/secure*_router.json5`` with only
the listen endpoint and the secret paths pointed there.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from benchmarks.harness import free_port
from bifrost_cli.profiles import PROFILES, PROGRAMS, SECURE_SETTINGS
from common import topics
from common.bus import Bus, BusConfig, open_session
from common.errors import ConfigError
from common.messages import (
    LowerBody,
    SafetyCommand,
    now_ns,
)
from tests.samples import joint_command, keypoints, reference, robot_state

ROOT = Path(__file__).resolve().parents[1]
ROBOT_ID = "sec"
pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is needed to make certificates"
)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(
        [str(ROOT / "deploy" / "make_certs.sh"), str(out)], check=True, capture_output=True
    )
    return out


def secure_router(certs: Path, profile: str) -> tuple[zenoh.Session, int]:
    port = free_port()
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / profile))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    for key, name in (
        ("listen_private_key", "router.key"),
        ("listen_certificate", "router.pem"),
        ("root_ca_certificate", "ca.pem"),
    ):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / name)))
    conf.insert_json5(
        "transport/auth/usrpwd/dictionary_file", json.dumps(str(certs / "usrpwd.txt"))
    )
    return zenoh.open(conf), port


def client_cfg(certs: Path, port: int, identity: str) -> BusConfig:
    return BusConfig(
        robot_id=ROBOT_ID,
        connect=(f"tls/localhost:{port}",),
        config_file=str(certs / f"client_{identity}.json5"),
    )


@pytest.fixture(params=["secure_router.json5", "secure_mtls_router.json5"])
def router(request, certs):
    session, port = secure_router(certs, request.param)
    yield port
    session.close()


def test_no_or_wrong_credentials_cannot_connect(router, certs, tmp_path):
    # TLS trusted, but no user/password: client mode fails to open, visibly.
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{router}"]))
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    # A real identity's profile with a wrong password.
    text = (certs / "client_capture.json5").read_text()
    password = (certs / "password_capture").read_text().strip()
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(text.replace(password, "0" * len(password)))
    with pytest.raises(ConfigError, match="cannot open"):
        Bus(
            BusConfig(robot_id="sec", connect=(f"tls/localhost:{router}",), config_file=str(wrong)),
            "intruder",
        )
    # Plain TCP is not offered at all.
    with pytest.raises(ConfigError):
        Bus(BusConfig(robot_id="sec", connect=(f"tcp/127.0.0.1:{router}",)), "plain")


#: What each identity may publish (key suffixes below ``bifrost/<robot_id>/``): the
#: least-privilege table of deploy/zenoh/secure*_router.json5, written out on its own here.
#: The services an identity holds heartbeats for are also the liveliness tokens it may hold.
MAY_PUBLISH: dict[str, set[str]] = {
    "robot": {
        "robot/state",
        "robot/camera/left",
        "heartbeat/robot",
        "heartbeat/cameras",
        "safety/command",
    },
    "controller": {"controller/command", "heartbeat/controller", "safety/command"},
    "retarget": {
        "retarget/reference",
        "retarget/gripper",
        "retarget/q_low",
        "heartbeat/retarget",
    },
    "capture": {"capture/keypoints", "capture/gripper", "capture/camera/left", "heartbeat/capture"},
    "policy": {"policy/action", "heartbeat/policy"},
    "recorder": {"heartbeat/recorder"},
    "status": {"heartbeat/status"},
    "viewer": {"heartbeat/viewer"},
    "replay": {
        "capture/keypoints",
        "capture/gripper",
        "capture/camera/left",
        "retarget/q_low",
        "heartbeat/replay",
    },
    "operator": {"safety/command", "heartbeat/operator"},
}
SERVICES = sorted(
    {k.split("/")[1] for keys in MAY_PUBLISH.values() for k in keys if k.startswith("heartbeat/")}
)
#: Every key a sender tries: each topic of the table (every service's heartbeat) and the recorder's
#: control key.
PROBES = sorted(
    {t.suffix.format(side="left", service=s) for t in topics.TOPICS for s in SERVICES}
    | {"recorder/control"}
)


def alive_services(identity: str) -> set[str]:
    return {k.split("/")[1] for k in MAY_PUBLISH[identity] if k.startswith("heartbeat/")}


@pytest.fixture
def tls_router(certs):
    session, port = secure_router(certs, "secure_router.json5")
    yield port
    session.close()


def test_every_program_has_its_own_identity(certs):
    """``bifrost up --secure`` gives each bus program its identity's client profile (its own;
    the robot's for the robot's cameras), all made by make_certs.sh."""
    users = {line.split(":")[0] for line in (certs / "usrpwd.txt").read_text().splitlines()}
    assert users == set(MAY_PUBLISH)
    bus_programs = [p for p in PROGRAMS.values() if p.bus]
    assert {p.secure_identity for p in bus_programs} <= users
    for p in bus_programs:
        assert SECURE_SETTINGS[p.zenoh] == f"deploy/certs/client_{p.secure_identity}.json5"
        assert (certs / f"client_{p.secure_identity}.json5").is_file()
    assert SECURE_SETTINGS["ZENOH_CLIENT"] == "deploy/certs/client_operator.json5"
    # The plain profiles keep one client profile for every service.
    for profile in PROFILES.values():
        values = profile.resolved({"CONNECT": "tcp/10.0.0.2:7447"})
        assert {values[p.zenoh] for p in bus_programs} == {values["ZENOH_CLIENT"]}


@pytest.mark.parametrize("identity", sorted(MAY_PUBLISH))
def test_identity_publishes_only_its_own_keys(tls_router, certs, identity):
    """Through the router, a put is delivered only on the sender's own keys; so is a liveliness
    token."""
    base = f"bifrost/{ROBOT_ID}/"
    delivered: Counter[str] = Counter()
    with (
        open_session(client_cfg(certs, tls_router, "status")) as listener,
        Bus(client_cfg(certs, tls_router, identity), identity) as sender,
    ):
        listener.declare_subscriber(
            base + "**", lambda s: delivered.update([str(s.key_expr).removeprefix(base)])
        )
        tokens = [
            sender.session.liveliness().declare_token(topics.alive_key(ROBOT_ID, s))
            for s in SERVICES
            if s != identity
        ]
        time.sleep(0.5)  # declarations reach the router
        for _ in range(3):
            for suffix in PROBES:
                sender.session.put(base + suffix, b"probe")
        time.sleep(0.5)
        alive = {
            str(r.ok.key_expr).removeprefix(base + "alive/")
            for r in listener.liveliness().get(base + "alive/*", timeout=2)
            if r.ok is not None
        }
        for token in tokens:
            token.undeclare()
    foreign = sorted(set(delivered) - MAY_PUBLISH[identity])
    missing = sorted(MAY_PUBLISH[identity] - set(delivered))
    assert not foreign, f"the ACL let {identity!r} publish on {foreign}"
    assert not missing, f"the ACL kept {identity!r} from its own keys {missing}"
    assert alive == alive_services(identity), (
        f"{identity!r} holds liveliness tokens {sorted(alive)}"
    )


def test_estop_and_rearm_only_from_operator_controller_robot(tls_router, certs):
    """The robot bridge receives SafetyCommands from the operator, the controller and the robot
    identity only."""
    with Bus(client_cfg(certs, tls_router, "robot"), "robot") as robot:
        sub = robot.subscriber(topics.SAFETY)
        senders = [
            Bus(client_cfg(certs, tls_router, identity), identity)
            for identity in sorted(MAY_PUBLISH)
        ]
        try:
            pubs = [bus.publisher(topics.SAFETY) for bus in senders]
            time.sleep(0.5)
            for pub in pubs:
                pub.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
            pubs[[b.service for b in senders].index("operator")].put(
                SafetyCommand(stamp_ns=now_ns(), action="rearm")
            )
            time.sleep(0.5)
        finally:
            for bus in senders:
                bus.close()
        got = [(m.source, m.action) for m in sub.drain()]
    assert sorted(got) == [
        ("controller", "estop"),
        ("operator", "estop"),
        ("operator", "rearm"),
        ("robot", "estop"),
    ]


def test_replay_identity_never_drives_a_robot(tls_router, certs):
    """A replay's keypoints and q_low are delivered; its references, commands, state and re-arm are
    not."""
    sent = [
        (topics.KEYPOINTS, keypoints()),
        (topics.LOWER_BODY, LowerBody(stamp_ns=0, joint_pos=np.zeros(15))),
        (topics.REFERENCE, reference(root_pos_m=(0.0, 0.0, 0.0))),
        (topics.JOINT_COMMAND, joint_command()),
        (topics.ROBOT_STATE, robot_state()),
        (topics.SAFETY, SafetyCommand(stamp_ns=0, action="rearm")),
    ]
    with (
        Bus(client_cfg(certs, tls_router, "controller"), "controller") as live,
        Bus(client_cfg(certs, tls_router, "replay"), "replay") as replay,
    ):
        subs = {topic.name: live.subscriber(topic, newest_only=False) for topic, _ in sent}
        pubs = {topic.name: replay.publisher(topic) for topic, _ in sent}
        time.sleep(0.5)
        for _ in range(10):
            for topic, msg in sent:
                pubs[topic.name].put(dataclasses.replace(msg, stamp_ns=now_ns()))
            time.sleep(0.01)
        time.sleep(0.5)
        received = {name: sub.received for name, sub in subs.items()}
    assert received == {
        "keypoints": 10,
        "q_low": 10,
        "reference": 0,
        "joint_command": 0,
        "robot_state": 0,
        "safety": 0,
    }


def test_only_the_recorder_answers_and_only_status_and_operator_ask(tls_router, certs):
    """Episode control: an impostor's queryable gets no query, and only status and operator reach
    the recorder."""
    key = topics.recorder_control_key(ROBOT_ID)
    cfgs = {
        i: client_cfg(certs, tls_router, i)
        for i in ("recorder", "capture", "status", "operator", "replay", "retarget")
    }
    with open_session(cfgs["recorder"]) as recorder, open_session(cfgs["capture"]) as impostor:
        recorder.declare_queryable(key, lambda q: q.reply(q.key_expr, b"recorder"))
        impostor.declare_queryable(key, lambda q: q.reply(q.key_expr, b"impostor"))
        time.sleep(0.5)
        answers = {}
        for asker in ("status", "operator", "replay", "retarget"):
            with open_session(cfgs[asker]) as session:
                answers[asker] = [
                    r.ok.payload.to_bytes() for r in session.get(key, timeout=2) if r.ok is not None
                ]
    assert answers == {
        "status": [b"recorder"],
        "operator": [b"recorder"],
        "replay": [],
        "retarget": [],
    }


def test_mtls_router_has_the_same_rules(certs):
    """The mTLS router differs only in asking for client certificates, whose common name must match
    the user."""

    def acl(profile: str) -> dict:
        return json.loads(
            zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / profile)).get_json(
                "access_control"
            )
        )

    plain, mtls = acl("secure_router.json5"), acl("secure_mtls_router.json5")
    assert mtls["subjects"] == [
        {**s, "cert_common_names": s["usernames"]} for s in plain["subjects"]
    ]
    assert {k: v for k, v in mtls.items() if k != "subjects"} == {
        k: v for k, v in plain.items() if k != "subjects"
    }
    assert {s["id"] for s in plain["subjects"]} == set(MAY_PUBLISH)


def test_mtls_replay_cannot_command(certs):
    session, port = secure_router(certs, "secure_mtls_router.json5")
    try:
        with (
            Bus(client_cfg(certs, port, "robot"), "robot") as robot,
            Bus(client_cfg(certs, port, "replay"), "replay") as replay,
        ):
            sub, heard = (
                robot.subscriber(topics.JOINT_COMMAND),
                robot.subscriber(topics.HEARTBEAT, service="replay"),
            )
            time.sleep(0.5)
            pub = replay.publisher(topics.JOINT_COMMAND)
            for _ in range(10):
                pub.put(joint_command(now_ns()))
                replay.heartbeat(force=True)
                time.sleep(0.02)
            time.sleep(0.5)
            assert sub.received == 0 and heard.received == 10
    finally:
        session.close()


def test_mtls_stolen_password_without_certificate(certs, tmp_path):
    """Under mTLS the controller identity needs its certificate too, not only its password."""
    session, port = secure_router(certs, "secure_mtls_router.json5")
    try:
        stolen = tmp_path / "stolen.json5"
        text = (certs / "client_capture.json5").read_text()
        stolen.write_text(
            text.replace('user: "capture"', 'user: "controller"').replace(
                (certs / "password_capture").read_text().strip(),
                (certs / "password_controller").read_text().strip(),
            )
        )
        cfg = BusConfig(robot_id="sec", connect=(f"tls/localhost:{port}",), config_file=str(stolen))
        with (
            Bus(client_cfg(certs, port, "recorder"), "recorder") as listener,
            Bus(cfg, "thief") as thief,
        ):
            sub = listener.subscriber(topics.JOINT_COMMAND)
            time.sleep(0.5)
            pub = thief.publisher(topics.JOINT_COMMAND)
            for _ in range(20):
                pub.put(joint_command(now_ns()))
                time.sleep(0.02)
            time.sleep(0.5)
            assert sub.received == 0
    finally:
        session.close()


SIM_MISSING = [
    m
    for m in ("capture", "retarget", "robot", "controller", "recorder")
    if importlib.util.find_spec(f"services.{m}.__main__") is None
]


UP_BOUND_S = 180.0  # bifrost up → every service ok [s]


def log_tails(run, body: dict | None, lines: int = 15) -> str:
    """The last ``lines`` lines of the log of each service that is not ok (all without a
    status), and of supervisord's, in ``run`` (a :class:`~bifrost_cli.supervisor.RunDir`):
    what a failed start-up leaves to read."""
    names = [n for n, s in (body or {}).get("services", {}).items() if not s["ok"]] or [
        p.stem for p in sorted(run.logs.glob("*.log")) if p.stem != "supervisord"
    ]
    out = []
    for name in [*names, "supervisord"]:
        log = run.log(name)
        text = log.read_text(errors="replace").splitlines()[-lines:] if log.exists() else []
        out.append(f"--- {log}\n" + "\n".join(text))
    return "\n".join(out)


@pytest.mark.slow
@pytest.mark.skipif(bool(SIM_MISSING), reason=f"needs services {SIM_MISSING} (not landed yet)")
def test_bifrost_up_sim_secure(certs, tmp_path):
    """``bifrost up sim --secure``: every service as its own identity, the controller active.

    The overrides are those of ``bifrost up --secure`` (``SECURE_SETTINGS``), with the
    secrets taken from the temporary directory instead of deploy/certs/.
    """
    from bifrost_cli.cli import fetch_json, fetch_status, format_status
    from bifrost_cli.supervisor import down, up

    router = tmp_path / "router.json5"
    router.write_text(
        (ROOT / SECURE_SETTINGS["ZENOH_ROUTER"]).read_text().replace("deploy/certs/", f"{certs}/")
    )
    port, http, viewer = free_port(), free_port(), free_port()
    overrides = {k: v.replace("deploy/certs/", f"{certs}/") for k, v in SECURE_SETTINGS.items()}
    t0 = time.monotonic()
    run = up(
        "sim",
        tmp_path / "run",
        overrides={
            **overrides,
            "ZENOH_ROUTER": str(router),
            "LISTEN": f"tls/127.0.0.1:{port}",
            "CONNECT": f"tls/localhost:{port}",
            "STATUS_PORT": str(http),
            "VIEWER_PORT": str(viewer),
            "RECORDINGS": str(tmp_path / "rec"),
        },
    )
    try:
        settings = run.settings()
        for name in PROFILES["sim"].bus_services() + ("status",):
            assert settings[PROGRAMS[name].zenoh] == str(certs / f"client_{name}.json5")
        # Nine processes import torch, MuJoCo, Pinocchio and viser at once: on a starved
        # 2-core host (one core's worth, other jobs beside it) the viewer alone took 47 s
        # to its first heartbeat, and a CI run went past 90 s.
        deadline, body = time.monotonic() + UP_BOUND_S, None
        while time.monotonic() < deadline:
            try:
                body = fetch_status(run.status_url(), timeout_s=1.0)
                rates = fetch_json(run.status_url(), "/topics")["topics"]
                if (
                    body["ok"]
                    and body["services"]["controller"]["state"] == "active"
                    and rates.get("bifrost/g1/controller/command", {}).get("rate_hz", 0) > 5
                    and body["services"]["robot"]["rates_hz"].get("state", 0) > 5
                ):
                    break
            except Exception:
                pass
            time.sleep(0.5)
        else:
            raise AssertionError(
                f"secured sim profile did not run in {UP_BOUND_S:.0f} s: "
                f"{body and format_status(body)}\n{log_tails(run, body)}"
            )
        print(
            f"\nsecured sim profile ok, controller active, {time.monotonic() - t0:.1f} s after up\n"
            + format_status(body)
        )
    finally:
        down(run.path)
