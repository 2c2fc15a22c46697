"""Acceptance 3: the secured Zenoh profile (TLS, mTLS, user/password, deny-by-default ACL).

Certificates and credentials come from ``deploy/make_certs.sh`` (openssl) into a temporary
directory; the router runs the committed ``deploy/zenoh/secure*_router.json5`` with only
the listen endpoint and the secret paths pointed there.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.messages import JointCommand, now_ns
from common.topics import HEARTBEAT, JOINT_COMMAND
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make certificates")


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run([str(ROOT / "deploy" / "make_certs.sh"), str(out)], check=True, capture_output=True)
    return out


def secure_router(certs: Path, profile: str) -> tuple[zenoh.Session, int]:
    port = free_port()
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh" / profile))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    for key, name in (("listen_private_key", "router.key"), ("listen_certificate", "router.pem"),
                      ("root_ca_certificate", "ca.pem")):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / name)))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(certs / "usrpwd.txt")))
    return zenoh.open(conf), port


def client_cfg(certs: Path, port: int, identity: str, service: str = "x") -> BusConfig:
    return BusConfig(robot_id="sec", connect=(f"tls/localhost:{port}",),
                     config_file=str(certs / f"client_{identity}.json5"))


def command() -> JointCommand:
    z = np.zeros(29)
    return JointCommand(stamp_ns=now_ns(), q_des=z, kp=z, kd=z, mode="active")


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
    text = (certs / "client_bifrost.json5").read_text()
    password = (certs / "password_bifrost").read_text().strip()
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(text.replace(password, "0" * len(password)))
    with pytest.raises(ConfigError, match="cannot open"):
        Bus(BusConfig(robot_id="sec", connect=(f"tls/localhost:{router}",), config_file=str(wrong)), "intruder")
    # Plain TCP is not offered at all.
    with pytest.raises(ConfigError):
        Bus(BusConfig(robot_id="sec", connect=(f"tcp/127.0.0.1:{router}",)), "plain")


def test_only_controller_publishes_joint_commands(router, certs):
    with Bus(client_cfg(certs, router, "bifrost"), "recorder") as listener, \
            Bus(client_cfg(certs, router, "bifrost"), "retarget") as impostor, \
            Bus(client_cfg(certs, router, "controller"), "controller") as controller:
        sub = listener.subscriber(JOINT_COMMAND)
        hb = listener.subscriber(HEARTBEAT, service="retarget")
        time.sleep(0.5)  # declarations reach the router
        bad, good = impostor.publisher(JOINT_COMMAND), controller.publisher(JOINT_COMMAND)
        for _ in range(20):
            bad.put(command())
            impostor.heartbeat(force=True)
            time.sleep(0.02)
        time.sleep(0.5)
        assert sub.received == 0, "the ACL let a non-controller identity publish joint commands"
        assert hb.received > 0, "the same identity must still publish its own keys (heartbeat)"
        for _ in range(20):
            good.put(command())
            time.sleep(0.02)
        time.sleep(0.3)
        assert sub.received >= 15
        assert sub.latest(max_age_s=5.0).source == "controller"
        # Liveliness works through the ACL (the status service relies on it).
        alive = [str(r.ok.key_expr) for r in listener.session.liveliness().get("bifrost/sec/alive/*", timeout=2)
                 if r.ok is not None]
        assert {"bifrost/sec/alive/controller", "bifrost/sec/alive/retarget"} <= set(alive)


def test_mtls_stolen_password_without_certificate(certs, tmp_path):
    """Under mTLS the controller identity needs its certificate too, not only its password."""
    session, port = secure_router(certs, "secure_mtls_router.json5")
    try:
        stolen = tmp_path / "stolen.json5"
        text = (certs / "client_bifrost.json5").read_text()
        stolen.write_text(text.replace('user: "bifrost"', 'user: "controller"').replace(
            (certs / "password_bifrost").read_text().strip(), (certs / "password_controller").read_text().strip()))
        cfg = BusConfig(robot_id="sec", connect=(f"tls/localhost:{port}",), config_file=str(stolen))
        with Bus(client_cfg(certs, port, "bifrost"), "recorder") as listener, Bus(cfg, "thief") as thief:
            sub = listener.subscriber(JOINT_COMMAND)
            time.sleep(0.5)
            pub = thief.publisher(JOINT_COMMAND)
            for _ in range(20):
                pub.put(command())
                time.sleep(0.02)
            time.sleep(0.5)
            assert sub.received == 0
    finally:
        session.close()


SIM_MISSING = [m for m in ("capture", "retarget", "robot", "controller", "recorder")
               if __import__("importlib.util").util.find_spec(f"services.{m}.__main__") is None]


@pytest.mark.slow
@pytest.mark.skipif(bool(SIM_MISSING), reason=f"needs services {SIM_MISSING} (not landed yet)")
def test_sim_profile_runs_secured(certs, tmp_path):
    """The whole sim profile on the secured bus: the controller's identity drives the robot."""
    from bifrost_cli.cli import fetch_json, fetch_status
    from bifrost_cli.supervisor import down, up

    router = tmp_path / "router.json5"
    router.write_text((ROOT / "deploy" / "zenoh" / "secure_router.json5").read_text()
                      .replace("deploy/certs/", f"{certs}/"))
    port, http = free_port(), free_port()
    run = up("sim", tmp_path / "run", overrides={
        "LISTEN": f"tls/127.0.0.1:{port}", "CONNECT": f"tls/localhost:{port}", "STATUS_PORT": str(http),
        "ZENOH_ROUTER": str(router), "ZENOH_CLIENT": str(certs / "client_bifrost.json5"),
        "ZENOH_CONTROLLER": str(certs / "client_controller.json5"), "RECORDINGS": str(tmp_path / "rec")})
    try:
        deadline, body = time.monotonic() + 90, None
        while time.monotonic() < deadline:
            try:
                body = fetch_status(run.status_url(), timeout_s=1.0)
                topics = fetch_json(run.status_url(), "/topics")["topics"]
                if body["ok"] and topics.get("bifrost/g1/controller/command", {}).get("rate_hz", 0) > 5 \
                        and body["services"]["robot"]["rates_hz"].get("state", 0) > 5:
                    break
            except Exception:
                pass
            time.sleep(0.5)
        else:
            raise AssertionError(f"secured sim profile did not run: {body}")
    finally:
        down(run.path)
