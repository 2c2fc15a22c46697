"""One backend mechanism: each service's config holds a union of backend configs, which
tyro turns into subcommands, and the registry builds the backend from the config's type.

Every registered backend is a subcommand of its service's ``--help``, with every one of
its settings on the command line.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import tyro

from services.capture.camera import CameraConfig
from services.capture.service import CaptureConfig, SourceConfig
from services.capture.source import available_sources
from services.controller.config import ControllerConfig, TrackerConfig
from services.retarget.base import available_retargeters
from services.retarget.service import RetargetConfig, RetargeterConfig
from services.robot.base import available_robots
from services.robot.mujoco_sim import SimConfig
from services.robot.service import RobotBackendConfig, RobotServiceConfig
from services.robot.unitree import UnitreeConfig
from tracking.mjlab_onnx import MjlabConfig
from tracking.tracker import available_trackers

ROOT = Path(__file__).resolve().parents[1]
#: Settings tyro cannot put on a command line (set in code): SKR's calibrated per-keypoint
#: offsets are a mapping of Keypoint → KeypointOffset.
NOT_ON_CLI = {("SkrConfig", "offsets")}

#: service module → (config, the union field, its union, the registered backend names).
SERVICES = {
    "services.robot": (RobotServiceConfig, "robot", RobotBackendConfig, available_robots),
    "services.controller": (ControllerConfig, "tracker", TrackerConfig, available_trackers),
    "services.retarget": (RetargetConfig, "retargeter", RetargeterConfig, available_retargeters),
    "services.capture": (CaptureConfig, "source", SourceConfig, lambda: ("rig", "sim")),
}


def _choices(union) -> dict[str, type]:
    """Subcommand name → backend config type of a union of ``Annotated[Config, subcommand]``."""
    out = {}
    for arm in typing.get_args(union):
        cls, *marks = typing.get_args(arm)
        out[next(m.name for m in marks if hasattr(m, "name"))] = cls
    return out


def _help(cls: type, args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as end:
        tyro.cli(cls, args=[*args, "--help"])
    assert end.value.code == 0
    return capsys.readouterr().out


def test_every_registered_backend_is_a_subcommand():
    for module, (_, _field, union, names) in SERVICES.items():
        assert sorted(_choices(union)) == sorted(names()), module
    # Capture's rig runs three registered sources; with the sim they are all of them.
    rig = {f.name for f in dataclasses.fields(_choices(SourceConfig)["rig"])}
    assert rig | {"sim"} == set(available_sources())


@pytest.mark.parametrize("module", sorted(SERVICES))
def test_service_help_lists_its_backends(module):
    """``python -m <service> --help``, the real entry point, names every backend."""
    cls, field, union, _ = SERVICES[module]
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    for name in _choices(union):
        assert f"{field}:{name}" in out.stdout, f"{module} --help lacks {field}:{name}"


@pytest.mark.parametrize("module", sorted(SERVICES))
def test_each_backend_help_lists_its_settings(module, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    cls, field, union, _ = SERVICES[module]
    for name, backend in _choices(union).items():
        text = _help(cls, [f"{field}:{name}"], capsys)
        for f in dataclasses.fields(backend):
            if (backend.__name__, f.name) in NOT_ON_CLI:
                continue
            flag = f"--{field}.{f.name.replace('_', '-')}"
            assert flag in text, f"{module} {field}:{name} --help lacks {flag}"


def test_subcommand_settings_reach_the_backend_config():
    cfg = tyro.cli(
        RobotServiceConfig,
        args=["robot:unitree", "--robot.network-interface", "enp3s0", "--rt-priority", "45"],
    )
    assert isinstance(cfg.robot, UnitreeConfig)
    assert cfg.robot.network_interface == "enp3s0" and cfg.rt_priority == 45
    # Parent options may follow the subcommand; the bridge's sim runs in realtime mode.
    cfg = tyro.cli(
        RobotServiceConfig, args=["robot:mujoco", "--robot.no-table", "--rt-priority", "9"]
    )
    assert isinstance(cfg.robot, SimConfig)
    assert not cfg.robot.table and cfg.robot.mode == "realtime" and cfg.rt_priority == 9
    cfg = tyro.cli(ControllerConfig, args=["tracker:mjlab", "--tracker.policy-path", "p.onnx"])
    assert isinstance(cfg.tracker, MjlabConfig) and cfg.tracker.policy_path == "p.onnx"
    cfg = tyro.cli(RetargetConfig, args=["retargeter:gmr", "--retargeter.num-keypoints", "7"])
    assert cfg.num_keypoints == 7 and type(cfg.retargeter).__name__ == "GmrConfig"
    cfg = tyro.cli(CaptureConfig, args=["source:rig", "--source.camera.size", "112"])
    assert [type(c).__name__ for c in cfg.sources] == [
        "PicoConfig",
        "GripperConfig",
        "CameraConfig",
    ]
    assert isinstance(cfg.sources[2], CameraConfig) and cfg.sources[2].size == 112
