"""The controller against bad reference stamps and jumps, and operator e-stop / re-arm.

Lockstep with the real MuJoCo G1 and TWIST2 (``run_lockstep``), and the controller
service on a real Zenoh bus for the safety/command subscription.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from benchmarks.harness import running
from common.bus import Bus
from common.messages import JointCommand, Reference, RobotState, SafetyCommand, now_ns
from common.topics import HEARTBEAT, ROBOT_STATE, SAFETY
from services.capture.synthetic import motion
from services.controller import ControllerConfig, SafetyConfig
from services.controller.loop import LOCKSTEP_T0_NS, ControllerCore, run_lockstep
from services.controller.safety import Fault, Mode
from services.controller.service import run as run_controller
from services.robot.mujoco_sim import MujocoSimRobot
from services.robot.service import RobotServiceConfig
from services.robot.service import run as run_robot
from tests.samples import robot_state
from tracking.reference import ReferenceLimits, ReferenceWindow, StateGate
from world.g1_sim import SimConfig

HOUR_NS = 3600 * 10**9


def _stand(t0_ns: int = LOCKSTEP_T0_NS):
    mo = motion("stand")
    return lambda t: mo.at(t, stamp_ns=t0_ns + int(t * 1e9), seq=int(round(t * 50)))


def test_reference_velocities_are_clipped_to_the_limits():
    limits = ReferenceLimits()
    w = ReferenceWindow(span=1, limits=limits)
    ref = motion("stand").at(0.0, stamp_ns=LOCKSTEP_T0_NS)
    w.push(ref)
    yaw = 1.0  # 1 rad of yaw and 5 m in one 20 ms step: 50 rad/s and 250 m/s
    jumped = Reference(
        stamp_ns=ref.stamp_ns + 20_000_000,
        root_pos_m=ref.root_pos_m + [5.0, 0, 0],
        root_quat=np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
        joint_pos=ref.joint_pos + 1.0,
    )
    w.push(jumped)
    tgt = w.target()
    assert tgt is not None
    assert np.linalg.norm(tgt.root_lin_vel_w) == pytest.approx(limits.max_root_speed_m_s)
    assert tgt.root_lin_vel_w[0] > 0  # clipped by its norm: the direction is kept
    assert np.linalg.norm(tgt.root_ang_vel_w) == pytest.approx(limits.max_root_rate_rad_s)
    np.testing.assert_allclose(tgt.joint_vel, limits.max_joint_speed_rad_s)
    assert w.clipped == 1
    np.testing.assert_allclose(
        tgt.root_pos_m, jumped.root_pos_m
    )  # the pose itself is the reference's


def test_far_future_and_stale_references_are_rejected_and_never_wedge_the_window():
    """Once a second, a reference stamped an hour ahead, and one 20 minutes old: counted, never
    used."""
    cfg = ControllerConfig()
    core = ControllerCore(cfg)
    t0_ns = now_ns()  # a wall-clock time base, so that 20 minutes before it is a valid stamp
    good = _stand(t0_ns)
    sent = {"FutureStampError": 0, "StaleStampError": 0}

    def reference_at(t: float):
        k = int(round(t / cfg.dt_s))
        if k % 50 == 10:
            sent["FutureStampError"] += 1
            ref = good(t)
            return Reference(
                stamp_ns=ref.stamp_ns + HOUR_NS,
                root_pos_m=ref.root_pos_m + [5.0, 0, 0],
                root_quat=ref.root_quat,
                joint_pos=ref.joint_pos,
            )
        if k % 50 == 30:
            sent["StaleStampError"] += 1
            ref = good(t)
            return Reference(
                stamp_ns=ref.stamp_ns - HOUR_NS // 3,
                root_pos_m=ref.root_pos_m,
                root_quat=ref.root_quat,
                joint_pos=ref.joint_pos,
            )
        return good(t)

    with MujocoSimRobot(table=False) as robot:
        r = run_lockstep(robot, reference_at, 6.0, cfg, core=core, t0_ns=t0_ns)
    assert not r.fell
    k_active = r.modes.index("active")
    assert all(m == "active" for m in r.modes[k_active:]), sorted(set(r.modes[k_active:]))
    assert sent["FutureStampError"] >= 5
    assert {k: core.counters.rejected[k] for k in sent} == sent
    assert core.counters.rejected["OutOfOrderError"] == 0
    assert (
        core.counters.faults.get(Fault.REFERENCE_STALE.value, 0) < 10
    )  # only before the first reference
    newest = core.window.newest
    assert newest is not None and newest.stamp_ns < t0_ns + int(6.0 * 1e9)


def test_estop_damps_latched_while_commands_flow_and_rearm_ramps_back_in():
    cfg = ControllerConfig(safety=SafetyConfig(ramp_s=0.5))
    core = ControllerCore(cfg)
    k_estop, k_rearm = (
        150,
        158,
    )  # short: a damped G1 collapses within ~0.6 s, and a fallen one never starts
    log: list[tuple[int, str, JointCommand | None]] = []

    def on_tick(k, cmd, info):
        log.append((k, info.mode.value, cmd))
        if k == k_estop:
            core.push_safety(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
        elif k == k_rearm:
            core.push_safety(SafetyCommand(stamp_ns=now_ns(), action="rearm"))

    with MujocoSimRobot(table=False) as robot:
        r = run_lockstep(robot, _stand(), 7.0, cfg, core=core, on_tick=on_tick)
    assert r.modes[k_estop] == "active"
    estopped = log[k_estop + 1 : k_rearm + 1]
    assert all(m == "damping" for _, m, _ in estopped)
    assert all(c is not None and not np.any(c.kp) and np.all(c.kd > 0) for _, _, c in estopped), (
        "damping commands keep flowing while e-stopped"
    )
    after = r.modes[k_rearm + 1 :]
    k_ramp = after.index("ramp")
    assert (
        k_ramp >= cfg.safety.start_ticks - 1
    )  # the normal start: fresh inputs for start_ticks first
    assert "active" in after[k_ramp:] and after[-1] == "active"
    whys = [why for _, _, _, why in core.safety.transitions]
    assert whys.count("estop: test") == 1 and whys[whys.index("estop: test") + 1] == "start"
    assert not core.safety.estopped and core.safety.mode is Mode.ACTIVE
    assert not r.fell


def test_estop_and_rearm_over_the_bus_show_in_the_heartbeat(bus_config):
    stop = threading.Event()
    cfg = ControllerConfig(bus=bus_config, heartbeat_period_s=0.1)
    thread = threading.Thread(target=run_controller, args=(cfg, stop))
    thread.start()
    try:
        with Bus(bus_config, "operator") as bus:
            beats = bus.subscriber(HEARTBEAT, service="controller")
            pub = bus.publisher(SAFETY)
            seen: list = []

            def beat(pred) -> bool:
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline:
                    seen.extend(beats.drain())
                    if seen and pred(seen[-1]):
                        return True
                    time.sleep(0.05)
                return False

            assert beat(lambda b: b.info.get("estop") is False)
            pub.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
            assert beat(lambda b: b.info.get("estop") is True and b.state == "damping")
            pub.put(SafetyCommand(stamp_ns=now_ns(), action="rearm", reason="test"))
            assert beat(lambda b: b.info.get("estop") is False)
    finally:
        stop.set()
        thread.join(timeout=20)
    assert not thread.is_alive()


def _state(seq: int, stamp_ns: int, source: str = "robot") -> RobotState:
    return robot_state(stamp_ns, seq=seq, source=source)


def test_state_gate_takes_only_the_bridges_fresh_in_sequence_states():
    gate = StateGate("robot", ReferenceLimits(), seq_reset_s=0.2)
    t = now_ns()
    gate.push(_state(10, t))
    replayed = [
        _state(3, t - 20 * 60 * 10**9),  # a recording's state, 20 minutes old
        _state(11, t + HOUR_NS),  # a sender clock an hour ahead
        _state(12, t, source="replay"),  # another sender
        _state(9, t),
    ]  # behind the live sequence
    for s in replayed:
        gate.push(s)
    latest = gate.latest(1.0)
    assert latest is not None and latest.seq == 10
    assert gate.rejected == {
        "state_StaleStampError": 1,
        "state_FutureStampError": 1,
        "state_ForeignSourceError": 1,
        "state_OutOfOrderError": 1,
    }
    assert gate.latest(0.0) is None  # older than the max age by receipt
    time.sleep(0.25)  # a restarted bridge starts its sequence again once the old one went quiet
    gate.push(_state(1, now_ns()))
    latest = gate.latest(1.0)
    assert latest is not None and latest.seq == 1


def test_replayed_robot_states_on_the_bus_never_reach_the_controller(bus_config):
    """A second publisher of recorded (old-stamped) and foreign robot states beside the live
    sim: the controller counts them and keeps ticking on the live states."""
    robot_cfg = RobotServiceConfig(bus=bus_config, robot=SimConfig(mode="realtime", table=False))
    with (
        running(
            robot=(run_robot, robot_cfg),
            controller=(run_controller, ControllerConfig(bus=bus_config)),
        ) as out,
        Bus(bus_config, "robot") as rogue,  # claims the bridge's name: its stamps and seq betray it
    ):
        pub = rogue.publisher(ROBOT_STATE)
        old = now_ns() - 20 * 60 * 10**9
        time.sleep(1.0)
        for k in range(50):
            pub.put(_state(k, old + k * 5_000_000))
            time.sleep(0.01)
    rejected = out["controller"]["rejected_states"]
    assert rejected.get("state_StaleStampError", 0) == 50, rejected


def test_controller_follows_the_bridges_latch_when_it_missed_the_safety_commands():
    """A controller that missed e-stops (stopped past its Zenoh lease) latches from the bridge's
    heartbeat; a heartbeat older than the last safety command it applied is not followed."""
    from common.messages import Heartbeat
    from services.controller.loop import BRIDGE_SYNC_S
    from tracking.pd import PassThroughConfig

    core = ControllerCore(ControllerConfig(tracker=PassThroughConfig()))
    t = now_ns()
    beat = lambda estop, stamp: Heartbeat(stamp_ns=stamp, service="robot", info={"estop": estop})  # noqa: E731
    core.push_bridge_heartbeat(beat(True, t))
    core.tick(None, stamp_ns=t)
    assert core.safety.estopped and core.safety.mode is Mode.DAMPING
    core.push_safety(SafetyCommand(stamp_ns=t, action="rearm"))
    t_rearm = t + 10**9
    core.tick(None, stamp_ns=t_rearm)
    assert not core.safety.estopped
    core.push_bridge_heartbeat(beat(True, t_rearm + 10**8))  # sent before the bridge saw the re-arm
    core.tick(None, stamp_ns=t_rearm + 2 * 10**8)
    assert not core.safety.estopped
    core.push_bridge_heartbeat(beat(False, t_rearm + int(2 * BRIDGE_SYNC_S * 1e9)))
    core.tick(None, stamp_ns=t_rearm + int(2 * BRIDGE_SYNC_S * 1e9))
    assert not core.safety.estopped
