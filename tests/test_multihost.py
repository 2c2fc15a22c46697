"""Acceptance 2: two hosts as two network namespaces joined by a veth pair.

The "robot host" namespace (10.77.0.1/24) runs the router, retarget, the MuJoCo G1, the
controller and the status service under supervisord; the "GPU host" namespace
(10.77.0.2/24) runs the keypoint publisher (the capture service, simulated demonstrator).
Keypoints reach SKR only through the router across the veth link. Cutting the link makes
the controller hold and ``/status`` name the stale inputs; restoring it recovers without
any process restarting. Only addresses inside the namespaces made here are used.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import subprocess
import time

import pytest

from benchmarks.harness import run_module, spawn, stop_processes
from bifrost_cli.cli import fetch_json, fetch_status, format_status
from bifrost_cli.profiles import Profile
from bifrost_cli.supervisor import down, up

NEEDED = ("capture", "retarget", "robot", "controller")
MISSING = [
    f"services.{n}" for n in NEEDED if importlib.util.find_spec(f"services.{n}.__main__") is None
]
ROBOT_IP, GPU_IP, PORT = "10.77.0.1", "10.77.0.2", 7447
#: The Zenoh client configuration of a service on either host (``--bus.config-file``).
CLIENT_CONFIG = "deploy/zenoh/multi_host_client.json5"


def _netns_reason() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None:
        return "iproute2 `ip` is not installed"
    probe = f"bfprobe{os.getpid()}"
    out = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if out.returncode != 0:
        return f"`ip netns add` fails here: {out.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        bool(MISSING), reason=f"multi-host test needs {', '.join(MISSING)} (not landed yet)"
    ),
]


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


@contextlib.contextmanager
def two_hosts():
    """The robot host and the GPU host: two network namespaces joined by a veth pair (the
    test is skipped where namespaces cannot be made)."""
    reason = _netns_reason()
    if reason:
        pytest.skip(reason)
    tag = str(os.getpid() % 100000)
    robot, gpu, va, vb = f"bfrobot{tag}", f"bfgpu{tag}", f"bfa{tag}", f"bfb{tag}"
    sh("ip", "netns", "add", robot)
    sh("ip", "netns", "add", gpu)
    try:
        sh("ip", "link", "add", va, "type", "veth", "peer", "name", vb)
        sh("ip", "link", "set", va, "netns", robot)
        sh("ip", "link", "set", vb, "netns", gpu)
        sh("ip", "-n", robot, "addr", "add", f"{ROBOT_IP}/24", "dev", va)
        sh("ip", "-n", gpu, "addr", "add", f"{GPU_IP}/24", "dev", vb)
        for ns, dev in ((robot, va), (gpu, vb)):
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            sh("ip", "-n", ns, "link", "set", dev, "up")
        yield {"robot": robot, "gpu": gpu, "gpu_dev": vb}
    finally:
        subprocess.run(["ip", "netns", "del", robot], capture_output=True)
        subprocess.run(["ip", "netns", "del", gpu], capture_output=True)


@pytest.fixture
def hosts():
    with two_hosts() as h:
        yield h


def safety_cli(
    action: str, endpoint: str, run_dir: str, timeout_s: float, *args: str, netns: str = ""
) -> subprocess.CompletedProcess[str]:
    """``bifrost estop`` or ``bifrost rearm`` as a multi-host client of ``endpoint``.

    Args:
        run_dir: Its ``--run-dir`` (where a local supervisor would be).
        timeout_s: How long it waits for the robot bridge to confirm [s].
        args: Further arguments (``--reason``).
        netns: The network namespace it runs in (a host of :func:`two_hosts`), "" for this one.
    """
    return run_module(
        "bifrost_cli",
        action,
        "--bus.connect",
        endpoint,
        "--bus.config-file",
        CLIENT_CONFIG,
        "--run-dir",
        run_dir,
        "--timeout-s",
        str(timeout_s),
        *args,
        netns=netns,
        timeout_s=90,
    )


def poll(url: str, pred, timeout_s: float, period_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            body = fetch_status(url, timeout_s=1.0)
            if pred(body):
                return body, time.monotonic()
        except Exception:
            pass
        time.sleep(period_s)
    return None, time.monotonic()


def test_cut_and_restore_link(hosts, tmp_path):
    endpoint = f"tcp/{ROBOT_IP}:{PORT}"
    profile = Profile(
        "robot-netns",
        "robot host of the multi-host test",
        ("router", "retarget", "robot", "controller", "status"),
        settings={
            "ZENOH_ROUTER": "deploy/zenoh/multi_host_router.json5",
            "ZENOH_CLIENT": CLIENT_CONFIG,
            "ZENOH_CONTROLLER": CLIENT_CONFIG,
        },
    )
    run = up(
        profile,
        tmp_path / "run",
        launcher=("ip", "netns", "exec", hosts["robot"]),
        overrides={"LISTEN": endpoint, "CONNECT": endpoint, "RECORDINGS": str(tmp_path / "rec")},
    )
    capture = None
    try:
        url = f"unix://{run.path / 'status.sock'}"
        body, _ = poll(
            url,
            lambda b: all(b["services"].get(n, {}).get("up") for n in ("router", "retarget")),
            60,
        )
        assert body is not None, "robot host did not come up"
        # The GPU host: its keypoint publisher connects to the robot's router across the veth.
        capture = spawn(
            "services.capture",
            "--bus.connect",
            endpoint,
            "--bus.config-file",
            CLIENT_CONFIG,
            "source:sim",
            log=tmp_path / "capture.log",
            netns=hosts["gpu"],
        )

        def flowing(b):
            s = b["services"]
            return (
                all(s.get(n, {}).get("up") for n in NEEDED)
                and not s["controller"]["stale_inputs"]
                and not s["retarget"]["stale_inputs"]
                and s["controller"]["rates_hz"].get("reference", 0) > 10
            )

        body, _ = poll(url, lambda b: flowing(b) or capture.poll() is not None, 90)
        body = body if body and capture.poll() is None else None
        assert body is not None, (
            "stack did not come up flowing:\n"
            + format_status(fetch_status(url))
            + (tmp_path / "capture.log").read_text()[-2000:]
        )
        topics = fetch_json(url, "/topics")["topics"]
        assert topics["bifrost/g1/capture/keypoints"]["rate_hz"] > 10, (
            "keypoints do not cross the router"
        )
        pids = {p["name"]: p["pid"] for p in run.processes()}
        capture_pid = body["services"]["capture"]["pid"]

        sh("ip", "-n", hosts["gpu"], "link", "set", hosts["gpu_dev"], "down")
        t_cut = time.monotonic()

        def held(b):
            s = b["services"]
            return (
                s["controller"]["state"] == "hold"
                and "reference" in s["controller"]["stale_inputs"]
                and "keypoints" in s["retarget"]["stale_inputs"]
                and not s["capture"]["up"]
            )

        body, t_held = poll(url, held, 10)
        assert body is not None, "cut link not reported:\n" + format_status(fetch_status(url))
        controller, body_cut = body["services"]["controller"], body
        assert any("reference" in w for w in controller["why"])
        time.sleep(3.0)  # cut past the hold timeout (2 s): the G1 stands on the held reference
        assert fetch_status(url)["services"]["controller"]["state"] == "hold"

        sh("ip", "-n", hosts["gpu"], "link", "set", hosts["gpu_dev"], "up")
        t_restore = time.monotonic()
        body, t_back = poll(url, flowing, 30)
        assert body is not None, "did not recover after the link came back:\n" + format_status(
            fetch_status(url)
        )
        assert {p["name"]: p["pid"] for p in run.processes()} == pids, (
            "a robot-host process restarted"
        )
        assert capture.poll() is None and body["services"]["capture"]["pid"] == capture_pid, (
            "capture restarted"
        )
        body, _ = poll(url, lambda b: b["services"]["controller"]["state"] == "active", 10)
        assert body is not None, "controller did not ramp back:\n" + format_status(
            fetch_status(url)
        )
        print(
            f"\ncut → controller {controller['state']}, stale inputs named after"
            f" {t_held - t_cut:.2f} s (controller {controller['stale_inputs']}, retarget"
            f" {body_cut['services']['retarget']['stale_inputs']}); restore → inputs fresh again"
            f" after {t_back - t_restore:.2f} s, no restarts, controller now"
            f" {body['services']['controller']['state']}"
        )
    finally:
        if capture is not None:
            stop_processes([capture])
        down(run.path)
