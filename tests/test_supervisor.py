"""Profiles, supervisord configs and the `bifrost` CLI, under a real supervisord."""

from __future__ import annotations

import importlib
import importlib.util
import os
import signal
import sys
import time
from pathlib import Path

import pytest
import tyro

from benchmarks.harness import free_port, run_module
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
        out = run_module("bifrost_cli", cmd, "--help", timeout_s=60)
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

        out = run_module("bifrost_cli", "status", "--run-dir", str(run.path), timeout_s=30)
        assert "router" in out.stdout and "status" in out.stdout, out.stderr
        out = run_module("bifrost_cli", "logs", "nope", "--run-dir", str(run.path), timeout_s=30)
        assert out.returncode != 0 and "router" in out.stderr
    finally:
        assert down(run.path)
    assert RunDir.at(run.path).pid() is None


def test_profile_sets_the_robot_backend_and_unitree_network_interface():
    from services.robot.service import RobotServiceConfig
    from services.robot.unitree import UnitreeConfig
    from world.g1_sim import SimConfig

    robot = PROFILES["robot"]
    for given, want in ((None, None), ("enp3s0", "enp3s0")):
        values = robot.resolved({**SAMPLE, "NETWORK_INTERFACE": given})
        cfg = tyro.cli(RobotServiceConfig, args=program_argv(robot, "robot", values))
        assert isinstance(cfg.robot, UnitreeConfig) and cfg.robot.network_interface == want
    sim = PROFILES["sim"]
    cfg = tyro.cli(RobotServiceConfig, args=program_argv(sim, "robot", sim.resolved(SAMPLE)))
    assert isinstance(cfg.robot, SimConfig)
    # The rendered supervisord line takes the interface from bifrost up's environment.
    assert "robot:unitree --robot.network-interface '%(ENV_BIFROST_NETWORK_INTERFACE)s'" in (
        render_supervisor(robot)
    )


@pytest.mark.parametrize(
    "name, programs",
    [
        ("collect", {"router", "capture", "retarget", "recorder", "viewer", "status"}),
        (
            "sim-deploy",
            {"router", "robot", "cameras", "policy", "retarget", "controller", "status"},
        ),
    ],
)
def test_profile_runs_these_programs(name, programs):
    assert set(PROFILES[name].programs) == programs


def parsed(profile: Profile, name: str, settings: dict[str, str] | None = None):
    """The config a program of ``profile`` runs with: its command line as supervisord builds it
    (the rendered line, ``%(ENV_BIFROST_X)s`` expanded, split with shlex), parsed with tyro."""
    import shlex

    program = PROGRAMS[name]
    assert program.config is not None
    module, cls_name = program.config.split(":")
    values = profile.resolved({**SAMPLE, **(settings or {})})
    conf = render_supervisor(profile)
    line = conf.split(f"[program:{name}]\ncommand=", 1)[1].split("\n", 1)[0]
    argv = shlex.split(line % {f"ENV_BIFROST_{k}": v for k, v in values.items()})
    assert argv[:3] == [sys.executable, "-m", program.module]
    assert argv[3:] == program_argv(profile, name, values)
    return tyro.cli(getattr(importlib.import_module(module), cls_name), args=argv[3:])


def test_collect_profile_runs_the_rig_skr_in_collection_viewer_and_recorder():
    from common.wrist_camera import CameraConfig
    from services.capture.service import RigConfig

    collect = PROFILES["collect"]
    given = {
        "LEFT_GRIPPER": "/etc/bifrost/left.json",
        "RIGHT_GRIPPER": "/etc/bifrost/right.json",
        "LEFT_CAMERA": "2",
        "RIGHT_CAMERA": "/dev/video4",
        "CAMERA_LATENCY_S": "0.083",
    }
    rig = parsed(collect, "capture", given).source
    assert isinstance(rig, RigConfig) and isinstance(rig.camera, CameraConfig)
    assert (rig.gripper.left, rig.gripper.right) == (
        "/etc/bifrost/left.json",
        "/etc/bifrost/right.json",
    )
    assert (rig.camera.left, rig.camera.right, rig.camera.latency_s) == ("2", "/dev/video4", 0.083)
    # Unset grippers reach the capture as "" (named no driver: its dry run says so).
    rig = parsed(collect, "capture").source
    assert (rig.gripper.left, rig.gripper.right) == ("", "")
    assert parsed(collect, "retarget").mode == "collection"


def test_sim_deploy_profile_runs_sim_cameras_policy_skr_in_deployment_and_controller():
    from services.robot.cameras.scene import SceneConfig
    from world.g1_sim import SimConfig

    deploy = PROFILES["sim-deploy"]
    assert isinstance(parsed(deploy, "robot").robot, SimConfig)
    assert isinstance(parsed(deploy, "cameras").camera, SceneConfig)
    assert parsed(deploy, "retarget").mode == "deployment"
    policy = parsed(deploy, "policy", {"POLICY_CHECKPOINT": "/ckpt/tiny.pt"})
    assert policy.checkpoint == "/ckpt/tiny.pt"


def test_robot_profile_takes_the_deployment_mode_and_the_grippers_and_gpu_closes_the_loop():
    from common.wrist_camera import CameraConfig
    from services.robot.unitree import UnitreeConfig

    robot, gpu = PROFILES["robot"], PROFILES["gpu"]
    assert parsed(robot, "retarget").mode == "collection"
    assert parsed(robot, "retarget", {"RETARGET_MODE": "deployment"}).mode == "deployment"
    bridge = parsed(robot, "robot").robot
    assert isinstance(bridge, UnitreeConfig) and (bridge.left_gripper, bridge.right_gripper) == (
        "",
        "",
    )
    bridge = parsed(robot, "robot", {"LEFT_GRIPPER": "/g/l.json", "RIGHT_GRIPPER": "/g/r.json"})
    assert (bridge.robot.left_gripper, bridge.robot.right_gripper) == ("/g/l.json", "/g/r.json")
    cams = parsed(robot, "cameras", {"LEFT_CAMERA": "4", "CAMERA_LATENCY_S": "0.1"}).camera
    assert isinstance(cams, CameraConfig) and (cams.left, cams.latency_s) == ("4", 0.1)
    # What the policy reads is published on the robot host; what it writes is read there.
    assert {"robot", "cameras", "retarget", "controller"} <= set(robot.programs)
    assert gpu.programs == ("policy",)
    # `bifrost up robot --mode deployment --left-gripper F` sets those settings.
    out = run_module("bifrost_cli", "up", "--help", timeout_s=60)
    for flag in ("--mode", "--left-gripper", "--right-gripper", "--left-camera", "--dry-run"):
        assert flag in out.stdout, flag


def test_up_collect_dry_run_lists_each_missing_device_and_fails(tmp_path):
    """On a host without the rig: every device the collection would open is named, each
    MISSING with its typed error, and nothing starts."""
    out = run_module(
        "bifrost_cli",
        "up",
        "collect",
        "--dry-run",
        "--run-dir",
        str(tmp_path / "run"),
        "--left-gripper",
        str(tmp_path / "left.json"),
        "--right-gripper",
        str(tmp_path / "right.json"),
        "--left-camera",
        str(tmp_path / "left.mp4"),
        "--right-camera",
        str(tmp_path / "right.mp4"),
        timeout_s=180,
    )
    assert out.returncode == 1, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    for head in ("pico:", "left gripper", "right gripper", "left camera", "right camera"):
        hits = [ln for ln in lines if head in ln and "MISSING: " in ln]
        assert len(hits) == 1, (head, out.stdout)
    assert any("left.json" in ln and "ConfigError" in ln for ln in lines), out.stdout
    assert any("left.mp4" in ln and "DeviceError" in ln for ln in lines), out.stdout
    assert "[capture] devices MISSING" in out.stdout
    # Every program's command line is printed; nothing was started.
    for name in PROFILES["collect"].programs:
        assert any(ln.startswith(f"[{name}] python -m {PROGRAMS[name].module}") for ln in lines)
    assert RunDir.at(tmp_path / "run").pid() is None and not (tmp_path / "run").exists()
    assert "terminate called" not in out.stderr
