"""``bifrost estop`` / ``bifrost rearm``: a real SafetyCommand on a real bus, confirmed by a
bridge's heartbeat."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from benchmarks.harness import spawn, stop_processes
from bifrost_cli.cli import main
from common.bus import Bus
from common.messages import SafetyCommand
from common.topics import SAFETY
from tests.test_multihost import (  # noqa: F401 - hosts: the two-namespace fixture
    CLIENT_CONFIG,
    PORT,
    ROBOT_IP,
    hosts,
    safety_cli,
)


class Bridge:
    """The robot bridge's side of the contract: latches on ``estop``, clears on ``rearm``, says so
    in
    ``info.estop`` of its heartbeat (``answer=False``: receives but never changes its flag)."""

    def __init__(self, bus_config, answer: bool = True):
        self.bus = Bus(bus_config, "robot")
        self.answer = answer
        self.estop = False
        self.received: list[SafetyCommand] = []
        self.sub = self.bus.subscriber(SAFETY, callback=self.on_command)
        self.beat()

    def on_command(self, cmd: SafetyCommand) -> None:
        self.received.append(cmd)
        if self.answer:
            self.estop = cmd.action == "estop"
        self.beat()

    def beat(self) -> None:
        self.bus.heartbeat("running", force=True, info={"estop": self.estop})

    def close(self) -> None:
        self.bus.close()


def cli(*args: str) -> None:
    main(list(args))


@pytest.fixture
def bridge(bus_config):
    made = []

    def make(answer: bool = True) -> Bridge:
        made.append(Bridge(bus_config, answer))
        time.sleep(0.2)  # let its subscriber's declaration reach the router
        return made[-1]

    yield make
    for b in made:
        b.close()


def test_estop_and_rearm_are_confirmed_by_the_bridge(bridge, router_endpoint, tmp_path, capsys):
    robot = bridge()
    bus = ("--bus.robot-id", "test", "--bus.connect", router_endpoint, "--run-dir", str(tmp_path))
    cli("estop", *bus, "--reason", "test")
    out = capsys.readouterr().out
    assert robot.estop and "robot test: e-stop latched (robot bridge confirmed after" in out
    assert robot.received and {c.action for c in robot.received} == {"estop"}
    assert len({c.stamp_ns for c in robot.received}) == 1, (
        "repeats carry one stamp: the same command"
    )
    assert robot.received[0].reason == "test" and robot.received[0].source == "bifrost-cli"
    assert [c.seq for c in robot.received] == list(range(1, len(robot.received) + 1))

    cli("rearm", *bus)
    assert not robot.estop and "e-stop cleared" in capsys.readouterr().out
    assert robot.received[-1].action == "rearm"


def test_defaults_come_from_the_run_dir(bridge, router_endpoint, tmp_path, capsys):
    robot = bridge()
    (tmp_path / "settings.json").write_text(
        json.dumps({"ROBOT_ID": "test", "CONNECT": router_endpoint})
    )
    cli("estop", "--run-dir", str(tmp_path))
    assert robot.estop and "robot test: e-stop latched" in capsys.readouterr().out


def test_estop_without_a_confirming_bridge_exits_non_zero(bridge, router_endpoint, tmp_path):
    bus = ("--bus.robot-id", "test", "--bus.connect", router_endpoint, "--run-dir", str(tmp_path))
    with pytest.raises(SystemExit) as no_bridge:
        cli("estop", *bus, "--timeout-s", "0.5")
    assert "no robot bridge confirmed" in str(no_bridge.value.code)
    assert "bifrost/test/heartbeat/robot" in str(no_bridge.value.code)

    deaf = bridge(answer=False)  # receives the command, heartbeat keeps saying estop=False
    with pytest.raises(SystemExit) as not_latched:
        cli("estop", *bus, "--timeout-s", "0.5")
    assert "still say estop=False" in str(not_latched.value.code)
    assert deaf.received and deaf.received[0].action == "estop"


@pytest.mark.slow
def test_estop_and_rearm_from_another_network_namespace(hosts, tmp_path):  # noqa: F811 - the fixture
    """The multi-host layout: router and the real robot bridge (MuJoCo) in the robot host's
    namespace,
    `bifrost estop` / `bifrost rearm` in the GPU host's, across the veth link."""
    endpoint = f"tcp/{ROBOT_IP}:{PORT}"
    procs = [spawn("common.router", "--listen", endpoint, netns=hosts["robot"])]
    try:
        time.sleep(1.0)
        procs.append(
            spawn(
                "services.robot",
                "--bus.connect",
                endpoint,
                "--bus.config-file",
                CLIENT_CONFIG,
                "robot:mujoco",
                "--robot.no-table",
                log=tmp_path / "robot.log",
                netns=hosts["robot"],
            )
        )

        def cli_in_gpu_host(action: str, timeout_s: float) -> subprocess.CompletedProcess:
            return safety_cli(action, endpoint, str(tmp_path), timeout_s, netns=hosts["gpu"])

        deadline = time.monotonic() + 60  # the bridge loads MuJoCo and its standby policy first
        out = cli_in_gpu_host("rearm", 2.0)  # a no-op on a fresh bridge; confirms once it beats
        while out.returncode != 0 and time.monotonic() < deadline and procs[-1].poll() is None:
            out = cli_in_gpu_host("rearm", 2.0)
        assert out.returncode == 0, out.stderr + (tmp_path / "robot.log").read_text()[-2000:]

        out = cli_in_gpu_host("estop", 3.0)
        assert out.returncode == 0, out.stderr
        assert "robot g1: e-stop latched (robot bridge confirmed after" in out.stdout
        assert "; bridge damping" in out.stdout, out.stdout  # the real bridge damps at once
        print(f"\n{out.stdout.strip()}")
        out = cli_in_gpu_host("rearm", 3.0)
        assert out.returncode == 0 and "robot g1: e-stop cleared" in out.stdout, out.stderr
        print(f"\n{out.stdout.strip()}")
    finally:
        stop_processes(reversed(procs))
