"""The ``sim-deploy`` profile under supervisord: the policy drives the MuJoCo G1.

Every program of the profile runs as supervisord starts it (router, robot sim, its wrist
cameras, policy with a small random checkpoint, SKR in deployment mode, controller,
status); the test only reads the bus: chunks, references and joint commands flow.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter

import pytest

from benchmarks.harness import free_port, wait_until
from bifrost_cli.profiles import PROFILES
from bifrost_cli.supervisor import down, up
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.topics import ACTION_CHUNK, JOINT_COMMAND, REFERENCE
from tests.test_policy_e2e import write_gentle_checkpoint

pytestmark = pytest.mark.slow
START_S = 120.0  # seven Python processes import torch/mujoco/pinocchio on 2 loaded cores


def router_bus(port: int, timeout_s: float = 30.0) -> Bus:
    """A bus session on the profile's router, once supervisord has started it."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Bus(BusConfig(robot_id="g1", connect=(f"tcp/127.0.0.1:{port}",)), "observer")
        except ConfigError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def test_sim_deploy_profile_closes_the_loop_under_supervisord(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    # The profile as shipped, with the policy on one CPU thread and a looser observation age
    # (a loaded 2-core host renders and infers slowly).
    profile = PROFILES["sim-deploy"]
    profile = dataclasses.replace(
        profile,
        args={
            **profile.args,
            "policy": ("--device", "cpu", "--num-threads", "1", "--max-obs-age-s", "0.5"),
        },
    )
    port = free_port()
    ckpt = write_gentle_checkpoint(tmp_path / "gentle.pt")
    run = up(
        profile,
        tmp_path / "run",
        overrides={
            "LISTEN": f"tcp/127.0.0.1:{port}",
            "CONNECT": f"tcp/127.0.0.1:{port}",
            "STATUS_PORT": str(free_port()),
            "POLICY_CHECKPOINT": str(ckpt),
        },
    )
    seen: Counter[str] = Counter()
    lock = threading.Lock()

    def count(what: str):
        def on(_msg) -> None:
            with lock:
                seen[what] += 1

        return on

    try:
        with router_bus(port) as bus:
            bus.subscriber(ACTION_CHUNK, callback=count("chunks"))
            bus.subscriber(REFERENCE, callback=count("references"))
            bus.subscriber(JOINT_COMMAND, callback=count("commands"))
            want = {"chunks": 3, "references": 30, "commands": 30}

            def flowed() -> bool:
                with lock:
                    return all(seen[k] >= n for k, n in want.items())

            wait_until(flowed, START_S, period_s=0.2)
            with lock:
                got = dict(seen)
            states = {p["name"]: p["statename"] for p in run.processes()}
        logs = {
            name: "\n".join(run.log(name).read_text(errors="replace").splitlines()[-8:])
            for name in profile.programs
            if run.log(name).exists()
        }
        assert all(got.get(k, 0) >= n for k, n in want.items()), (got, states, logs)
        assert set(states) == set(profile.programs) and set(states.values()) == {"RUNNING"}, (
            states,
            logs,
        )
        print(f"\nsim-deploy under supervisord: {got}")
    finally:
        down(run.path)
