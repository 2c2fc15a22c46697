"""Gripper commands through the robot bridge: guarded, clamped, measured back and recorded.

The gripper guard's rules on their own, then the bridge with the simulated G1 and its
UMI grippers on a real Zenoh bus, with the recorder writing a real mcap file.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np

from benchmarks.harness import running, wait_until
from common.bus import Bus
from common.messages import GripperCommand, RobotState, SafetyCommand, decode, encode, now_ns
from common.topics import GRIPPER_COMMAND, HEARTBEAT, ROBOT_STATE, SAFETY
from services.recorder.background import RecorderThread
from services.recorder.control import recorder_command
from services.recorder.reader import read_recording
from services.recorder.service import RecorderConfig
from services.robot.gripper_guard import GripperGuard, GripperGuardConfig
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot
from world.g1_sim import SimConfig
from world.gripper import STROKE_M

MS = 1_000_000


def _cmd(width, stamp_ns: int, source: str = "retarget") -> GripperCommand:
    return GripperCommand(stamp_ns=stamp_ns, width_m=width, source=source)


def test_guard_rejects_by_reason_and_clamps_to_the_stroke():
    cfg = GripperGuardConfig()
    guard = GripperGuard(cfg)
    now = now_ns()
    np.testing.assert_array_equal(guard.check(_cmd([0.03, 0.05], now), now, False), [0.03, 0.05])
    assert guard.clamped == 0
    np.testing.assert_array_equal(guard.check(_cmd([-0.01, 0.2], now), now, False), [0, STROKE_M])
    assert guard.clamped == 1
    late = now - int((cfg.max_age_s + 0.01) * 1e9)
    ahead = now + int((cfg.max_future_s + 0.01) * 1e9)
    assert guard.check(_cmd([0.03, 0.05], late), now, False) is None
    assert guard.check(_cmd([0.03, 0.05], ahead), now, False) is None
    assert guard.check(_cmd([0.03, 0.05], now, source="policy"), now, False) is None
    assert guard.check(_cmd([0.03, 0.05], now), now, True) is None
    assert guard.rejected == {"stale": 1, "future": 1, "foreign": 1, "estop": 1}
    assert guard.accepted == 2


def test_gripper_commands_reach_the_sim_grippers_and_are_recorded(bus_config, tmp_path):
    """Over the bus: widths move the fingers (clamped to the stroke), the measured widths come
    back in the robot state, bad commands are refused and counted, never applied; the
    recorder writes the commands and the measured widths."""
    sim = SimConfig(mode="realtime", grippers=True, table=False, freeze_until_command=False)
    rec_cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path))
    with (
        running(robot=(run_robot, RobotServiceConfig(bus=bus_config, robot=sim))),
        RecorderThread(rec_cfg),
        Bus(bus_config, "retarget") as bus,
        Bus(bus_config, "policy") as rogue,
    ):
        states = bus.subscriber(ROBOT_STATE)
        beats = bus.subscriber(HEARTBEAT, service="robot")
        pub = bus.publisher(GRIPPER_COMMAND)
        assert wait_until(lambda: states.received > 0, 10.0), "no robot state"
        assert recorder_command(bus.session, "test", "start", task="gripper")["ok"]

        def measured() -> np.ndarray:
            w = states.latest(1.0).gripper_width_m
            assert w is not None
            return w

        for _ in range(10):  # the right width is beyond the stroke: clamped, not refused
            pub.put(_cmd([0.02, 0.5], now_ns()))
            time.sleep(0.02)
        assert wait_until(lambda: np.allclose(measured(), [0.02, STROKE_M], atol=2e-3), 10.0), (
            measured()
        )
        # Refused, each for its reason, and never applied: stale, future, foreign, NaN.
        bad_widths = [0.08, 0.0]
        pub.put(_cmd(bad_widths, now_ns() - 2_000 * MS))
        pub.put(_cmd(bad_widths, now_ns() + 2_000 * MS))
        rogue.publisher(GRIPPER_COMMAND).put(_cmd(bad_widths, now_ns()))
        body = msgpack.unpackb(encode(_cmd(bad_widths, now_ns()), source="retarget"))
        nan = np.array([np.nan, 0.0])
        body["width_m"] = {"dtype": "<f8", "shape": [2], "data": nan.tobytes()}
        bus.session.put(pub.key, msgpack.packb(body, use_bin_type=True))
        time.sleep(0.5)
        np.testing.assert_allclose(measured(), [0.02, STROKE_M], atol=2e-3)
        pub.put(_cmd([0.06, 0.04], now_ns()))
        assert wait_until(lambda: np.allclose(measured(), [0.06, 0.04], atol=2e-3), 10.0), (
            measured()
        )
        # E-stop: refused while latched (the damped robot sinks: only the count is checked).
        bus.publisher(SAFETY).put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
        time.sleep(0.2)
        pub.put(_cmd(bad_widths, now_ns()))
        beat = []

        def counted() -> bool:
            beat.extend(beats.drain())
            e = beat[-1].errors if beat else {}
            return (
                all(
                    e.get(k, 0) == 1
                    for k in (
                        "gripper_stale",
                        "gripper_future",
                        "gripper_foreign",
                        "gripper_estop",
                    )
                )
                and e.get("NonFiniteError", 0) == 1
                and beat[-1].info["gripper_commands"] == 11
            )

        assert wait_until(counted, 10.0), beat[-1].errors if beat else "no heartbeat"
        assert beat[-1].info["gripper_clamped"] == 10
        files = recorder_command(bus.session, "test", "stop")["files"]
    rec = read_recording(files[0])
    commands = [decode(m.data, GripperCommand) for m in rec.by_topic(pub.key)]
    assert len(commands) >= 13 and commands[-1].width_m.tolist() == bad_widths
    widths = [decode(m.data, RobotState).gripper_width_m for m in rec.by_topic(states.key)]
    assert widths and all(w is not None for w in widths)
    widths = [np.asarray(w) for w in widths]
    assert any(np.allclose(w, [0.02, STROKE_M], atol=2e-3) for w in widths)
    assert any(np.allclose(w, [0.06, 0.04], atol=2e-3) for w in widths)
    assert rec.by_topic("_rejected/" + pub.key), "the NaN payload is kept as rejected"


def test_a_bridge_without_grippers_counts_the_commands_it_cannot_apply(bus_config):
    sim = SimConfig(mode="realtime", grippers=False, table=False)
    with (
        running(robot=(run_robot, RobotServiceConfig(bus=bus_config, robot=sim))) as out,
        Bus(bus_config, "retarget") as bus,
    ):
        states = bus.subscriber(ROBOT_STATE)
        assert wait_until(lambda: states.received > 0, 10.0), "no robot state"
        assert states.latest(1.0).gripper_width_m is None
        pub = bus.publisher(GRIPPER_COMMAND)
        for _ in range(3):
            pub.put(_cmd([0.02, 0.02], now_ns()))
            time.sleep(0.05)
        time.sleep(0.3)
    assert out["robot"]["gripper_ConfigError"] == 3 and out["robot"]["gripper_commands"] == 0
