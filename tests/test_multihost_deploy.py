"""Deployment across two hosts (#15 acceptance 4): two network namespaces joined by a veth.

The robot host runs the ``robot`` profile in deployment mode (``bifrost up robot --mode
deployment``) with the MuJoCo G1 and its simulated wrist cameras standing in for the real
robot and cameras; the GPU host runs the ``gpu`` profile (the policy, a small random
checkpoint), a client of the robot's router across the link. Chunks, references, joint
commands and gripper commands flow; cutting the link makes the controller hold.
"""

from __future__ import annotations

import dataclasses
import time

import pytest

from bifrost_cli.cli import fetch_json, fetch_status, format_status
from bifrost_cli.profiles import PROFILES
from bifrost_cli.supervisor import down, up
from tests.test_multihost import (  # noqa: F401 - hosts: the two-namespace fixture
    ROBOT_IP,
    hosts,
    poll,
    sh,
)
from tests.test_policy_e2e import write_gentle_checkpoint

pytestmark = pytest.mark.slow
PORT = 7447
CHUNKS = "bifrost/g1/policy/action"


def test_up_robot_in_deployment_and_up_gpu_close_the_loop_and_a_cut_holds(
    hosts,  # noqa: F811 - the fixture
    tmp_path,
    monkeypatch,
):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    robot = PROFILES["robot"]
    robot = dataclasses.replace(  # the sim as the robot
        robot, args={**robot.args, "robot": ("robot:mujoco",), "cameras": ("camera:sim",)}
    )
    gpu = PROFILES["gpu"]
    gpu = dataclasses.replace(  # one CPU thread, a looser observation age on a loaded host
        gpu,
        args={"policy": ("--device", "cpu", "--num-threads", "1", "--max-obs-age-s", "0.5")},
    )
    endpoint = f"tcp/{ROBOT_IP}:{PORT}"
    robot_run = up(
        robot,
        tmp_path / "robot",
        launcher=("ip", "netns", "exec", hosts["robot"]),
        overrides={"RETARGET_MODE": "deployment", "RECORDINGS": str(tmp_path / "rec")},
    )
    gpu_run = None
    try:
        gpu_run = up(
            gpu,
            tmp_path / "gpu",
            launcher=("ip", "netns", "exec", hosts["gpu"]),
            overrides={
                "CONNECT": endpoint,
                "POLICY_CHECKPOINT": str(write_gentle_checkpoint(tmp_path / "gentle.pt")),
            },
        )
        url = f"unix://{robot_run.path / 'status.sock'}"

        def flowing(b) -> bool:
            s = b["services"]
            return (
                fetch_json(url, "/topics")["topics"].get(CHUNKS, {}).get("rate_hz", 0) > 0
                and s["controller"]["rates_hz"].get("reference", 0) > 10
                and not s["controller"]["stale_inputs"]
                and s["robot"]["info"].get("gripper_commands", 0) > 10
            )

        body, _ = poll(url, flowing, 150, period_s=0.5)
        assert body is not None, "the loop did not close:\n" + format_status(fetch_status(url))
        time.sleep(5.0)  # steady state: the loop is still closed (rates dip between chunks)
        body, _ = poll(url, flowing, 30, period_s=0.5)
        assert body is not None, "the loop opened again:\n" + format_status(fetch_status(url))
        topics = fetch_json(url, "/topics")["topics"]
        chunk_hz = topics[CHUNKS]["rate_hz"]
        ref_hz = body["services"]["controller"]["rates_hz"]["reference"]
        grips = body["services"]["robot"]["info"]["gripper_commands"]
        assert body["services"]["retarget"]["info"]["mode"] == "deployment"

        sh("ip", "-n", hosts["gpu"], "link", "set", hosts["gpu_dev"], "down")
        t_cut = time.monotonic()

        def held(b) -> bool:
            c = b["services"]["controller"]
            return c["state"] == "hold" and "reference" in c["stale_inputs"]

        body, t_held = poll(url, held, 10)
        assert body is not None, "cut link: no hold\n" + format_status(fetch_status(url))
        print(
            f"\nchunks {chunk_hz:.1f} Hz across the link, controller references {ref_hz:.1f} Hz,"
            f" {grips} gripper commands applied by the sim; cut → controller"
            f" {body['services']['controller']['state']} after {t_held - t_cut:.2f} s"
        )
    finally:
        if gpu_run is not None:
            down(gpu_run.path)
        down(robot_run.path)
