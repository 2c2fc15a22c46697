"""Profiles, supervisord configs and the `bifrost` CLI, under a real supervisord."""

from __future__ import annotations

import importlib
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tyro

from benchmarks.harness import free_port
from bifrost_cli.cli import fetch_status
from bifrost_cli.profiles import PROFILES, PROGRAMS, Profile, program_argv, render_supervisor
from bifrost_cli.supervisor import RunDir, down, up

ROOT = Path(__file__).resolve().parents[1]


def test_committed_configs_are_current():
    for name, profile in PROFILES.items():
        path = ROOT / "deploy" / "supervisor" / f"{name}.conf"
        assert path.read_text() == render_supervisor(profile), (
            f"{path} is stale: run `bifrost render`"
        )


SAMPLE = {
    "ROOT": str(ROOT),
    "PYTHON": sys.executable,
    "RUN_DIR": "/srv/run",
    "CONNECT": "tcp/127.0.0.1:7447",
}


@pytest.mark.parametrize("name", [n for n, p in PROGRAMS.items() if p.config])
def test_program_args_map_onto_config_dataclass(name):
    """Every rendered command line parses with tyro against the service's config dataclass."""
    program = PROGRAMS[name]
    assert program.config is not None
    module, cls_name = program.config.split(":")
    if (
        importlib.util.find_spec(module.rsplit(".", 1)[0]) is None
        or importlib.util.find_spec(module) is None
    ):
        pytest.skip(f"{module} does not exist yet (the {name} service has not landed)")
    cls = getattr(importlib.import_module(module), cls_name)
    for profile in PROFILES.values():
        if name not in profile.programs:
            continue
        values = profile.resolved({**SAMPLE, "CONNECT": "tcp/10.0.0.2:7447"})
        cfg = tyro.cli(cls, args=program_argv(profile, name, values))
        assert cfg.bus.robot_id == values["ROBOT_ID"]
        assert cfg.bus.connect == (values["CONNECT"],)
        assert cfg.bus.config_file == values[program.zenoh]
        assert getattr(cfg, "service", getattr(cfg, "name", name)) == name, (
            "program name must be the service name"
        )
    spec = importlib.util.find_spec(program.module)
    assert spec is not None
    if (
        spec.submodule_search_locations is not None
        and importlib.util.find_spec(program.module + ".__main__") is None
    ):
        pytest.skip(
            f"{program.module}.__main__ does not exist yet (`python -m {program.module}` cannot"
            " run)"
        )


def test_every_profile_program_is_defined_once():
    for profile in PROFILES.values():
        assert set(profile.programs) <= set(PROGRAMS) and len(set(profile.programs)) == len(
            profile.programs
        )
    assert PROFILES["gpu"].required == ("CONNECT",)


def test_cli_help():
    for cmd in (
        "up",
        "down",
        "status",
        "logs",
        "record",
        "estop",
        "rearm",
        "render",
        "replay",
        "export",
    ):
        out = subprocess.run(
            [sys.executable, "-m", "bifrost_cli", cmd, "--help"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0 or "not installed" in out.stderr, (cmd, out.stderr)


def test_up_status_restart_down(tmp_path):
    """Router + status under supervisord: status sees the router through supervisor; restarts."""
    profile = Profile("ops-test", "router and status only", ("router", "status"))
    bus_port, http_port = free_port(), free_port()
    run = up(
        profile,
        tmp_path / "run",
        overrides={
            "LISTEN": f"tcp/127.0.0.1:{bus_port}",
            "CONNECT": f"tcp/127.0.0.1:{bus_port}",
            "STATUS_PORT": str(http_port),
        },
    )
    try:
        url = run.status_url()
        assert url.startswith("unix://") or url == f"http://127.0.0.1:{http_port}"
        deadline = time.monotonic() + 30
        body = None
        while time.monotonic() < deadline:
            try:
                body = fetch_status(url, timeout_s=1)
                if body["services"].get("router", {}).get("up") and body["services"].get(
                    "status", {}
                ).get("ok"):
                    break
            except Exception:
                pass
            time.sleep(0.2)
        assert body and body["services"]["router"]["supervisor"]["state"] == "RUNNING", body
        assert body["services"]["status"]["heartbeat_age_s"] < 1.5
        assert (run.logs / "router.log").exists() and (run.logs / "status.log").exists()
        assert oct(run.token_file.stat().st_mode & 0o777) == "0o600"

        # kill -9 the router: supervisord restarts it; the status service reconnects by itself.
        old = {p["name"]: p["pid"] for p in run.processes()}
        os.kill(old["router"], signal.SIGKILL)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:
            procs = {p["name"]: p for p in run.processes()}
            if (
                procs["router"]["statename"] == "RUNNING"
                and procs["router"]["pid"] != old["router"]
            ):
                break
            time.sleep(0.1)
        assert procs["router"]["pid"] != old["router"]
        while time.monotonic() - t0 < 10:
            try:
                body = fetch_status(url, timeout_s=1)
                if (
                    body["services"]["status"]["ok"]
                    and body["services"]["status"]["heartbeat_age_s"] < 1
                ):
                    break
            except Exception:
                pass
            time.sleep(0.2)
        assert body["services"]["status"]["ok"], body["services"]["status"]

        out = subprocess.run(
            [sys.executable, "-m", "bifrost_cli", "status", "--run-dir", str(run.path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert "router" in out.stdout and "status" in out.stdout, out.stderr
        out = subprocess.run(
            [sys.executable, "-m", "bifrost_cli", "logs", "nope", "--run-dir", str(run.path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode != 0 and "router" in out.stderr
    finally:
        assert down(run.path)
    assert RunDir.at(run.path).pid() is None


def test_profile_sets_the_robot_backend_and_unitree_network_interface():
    from services.robot.mujoco_sim import SimConfig
    from services.robot.service import RobotServiceConfig
    from services.robot.unitree import UnitreeConfig

    robot = PROFILES["robot"]
    for given, want in ((None, None), ("enp3s0", "enp3s0")):
        values = robot.resolved({**SAMPLE, "NETWORK_INTERFACE": given})
        cfg = tyro.cli(RobotServiceConfig, args=program_argv(robot, "robot", values))
        assert isinstance(cfg.robot, UnitreeConfig) and cfg.robot.network_interface == want
    sim = PROFILES["sim"]
    cfg = tyro.cli(RobotServiceConfig, args=program_argv(sim, "robot", sim.resolved(SAMPLE)))
    assert isinstance(cfg.robot, SimConfig)
    # The rendered supervisord line takes the interface from bifrost up's environment.
    assert "robot:unitree --robot.network-interface %(ENV_BIFROST_NETWORK_INTERFACE)s" in (
        render_supervisor(robot)
    )
