"""Deployment across two hosts (#15 acceptance 4): two network namespaces joined by a veth.

The robot host runs the ``robot`` profile in deployment mode (``bifrost up robot --mode
deployment``) with the MuJoCo G1 and its simulated wrist cameras standing in for the real
robot and cameras; the GPU host runs the ``gpu`` profile (the policy, a small random
checkpoint), a client of the robot's router across the link. Chunks, references, joint
commands and gripper commands flow; cutting the link makes the controller hold.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bifrost_cli.cli import fetch_json, fetch_status, format_status
from bifrost_cli.profiles import PROFILES
from bifrost_cli.supervisor import down, up
from tests.test_multihost import (  # noqa: F401 - hosts: the two-namespace fixture
    PORT,
    ROBOT_IP,
    hosts,
    poll,
    sh,
)
from tests.test_policy_e2e import write_gentle_checkpoint

pytestmark = pytest.mark.slow
#: The robot host's router, as a client on either host reaches it.
ENDPOINT = f"tcp/{ROBOT_IP}:{PORT}"
CHUNKS = "bifrost/g1/policy/action"


@contextlib.contextmanager
def deployment(namespaces: dict[str, str], workdir: Path) -> Iterator[str]:
    """``bifrost up robot --mode deployment`` on the robot host of ``namespaces`` (those of
    :func:`~tests.test_multihost.two_hosts`), the MuJoCo G1 and its simulated cameras as the
    robot, and ``bifrost up gpu`` on the GPU host (the policy on one CPU thread with a gentle
    random checkpoint, a client of the robot's router at ``ENDPOINT``); yields the robot
    host's status URL, both brought down on leaving.

    The services inherit this process's environment (set ``OMP_NUM_THREADS=1`` and
    ``MUJOCO_GL=egl`` first); run directories, logs and the checkpoint go under ``workdir``.
    """
    robot = PROFILES["robot"]
    robot = dataclasses.replace(  # the sim as the robot
        robot, args={**robot.args, "robot": ("robot:mujoco",), "cameras": ("camera:sim",)}
    )
    gpu = PROFILES["gpu"]
    gpu = dataclasses.replace(  # one CPU thread, a looser observation age on a loaded host
        gpu,
        args={"policy": ("--device", "cpu", "--num-threads", "1", "--max-obs-age-s", "0.5")},
    )
    robot_run = up(
        robot,
        workdir / "robot",
        launcher=("ip", "netns", "exec", namespaces["robot"]),
        overrides={"RETARGET_MODE": "deployment", "RECORDINGS": str(workdir / "rec")},
    )
    gpu_run = None
    try:
        gpu_run = up(
            gpu,
            workdir / "gpu",
            launcher=("ip", "netns", "exec", namespaces["gpu"]),
            overrides={
                "CONNECT": ENDPOINT,
                "POLICY_CHECKPOINT": str(write_gentle_checkpoint(workdir / "gentle.pt")),
            },
        )
        yield f"unix://{robot_run.path / 'status.sock'}"
    finally:
        if gpu_run is not None:
            down(gpu_run.path)
        down(robot_run.path)


def flowing(url: str, body: dict) -> bool:
    """The loop is closed (``body``: the robot host's ``/status`` at ``url``): chunks on the
    bus, references reach the controller, no stale controller input, the sim applies
    gripper commands."""
    s = body["services"]
    return (
        fetch_json(url, "/topics")["topics"].get(CHUNKS, {}).get("rate_hz", 0) > 0
        and s["controller"]["rates_hz"].get("reference", 0) > 10
        and not s["controller"]["stale_inputs"]
        and s["robot"]["info"].get("gripper_commands", 0) > 10
    )


def held(body: dict) -> bool:
    """The controller holds for want of references (``body``: the robot host's ``/status``)."""
    c = body["services"]["controller"]
    return c["state"] == "hold" and "reference" in c["stale_inputs"]


def test_up_robot_in_deployment_and_up_gpu_close_the_loop_and_a_cut_holds(
    hosts,  # noqa: F811 - the fixture
    tmp_path,
    monkeypatch,
):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    with deployment(hosts, tmp_path) as url:
        body, _ = poll(url, lambda b: flowing(url, b), 150, period_s=0.5)
        assert body is not None, "the loop did not close:\n" + format_status(fetch_status(url))
        time.sleep(5.0)  # steady state: the loop is still closed (rates dip between chunks)
        body, _ = poll(url, lambda b: flowing(url, b), 30, period_s=0.5)
        assert body is not None, "the loop opened again:\n" + format_status(fetch_status(url))
        topics = fetch_json(url, "/topics")["topics"]
        chunk_hz = topics[CHUNKS]["rate_hz"]
        ref_hz = body["services"]["controller"]["rates_hz"]["reference"]
        grips = body["services"]["robot"]["info"]["gripper_commands"]
        assert body["services"]["retarget"]["info"]["mode"] == "deployment"

        sh("ip", "-n", hosts["gpu"], "link", "set", hosts["gpu_dev"], "down")
        t_cut = time.monotonic()
        body, t_held = poll(url, held, 10)
        assert body is not None, "cut link: no hold\n" + format_status(fetch_status(url))
        print(
            f"\nchunks {chunk_hz:.1f} Hz across the link, controller references {ref_hz:.1f} Hz,"
            f" {grips} gripper commands applied by the sim; cut → controller"
            f" {body['services']['controller']['state']} after {t_held - t_cut:.2f} s"
        )
