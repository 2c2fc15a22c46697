"""The bridge's standby standing policy, in lockstep with the real MuJoCo G1.

The controller (ControllerCore, TWIST2) stands or moves the G1, then its commands stop
(a SIGKILLed or SIGSTOPped controller: the sim keeps its last PD target, as a real G1's
drivers do); after the bridge's hold timeout the standby takes over.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from common.errors import ConfigError
from common.geometry import mat_from_quat
from common.messages import JointCommand, RobotState
from services.capture.synthetic import motion
from services.controller import ControllerConfig
from services.controller.loop import ControllerCore
from services.robot.mujoco_sim import MujocoSimRobot, SimConfig
from services.robot.standby import STANDBY_SOURCE, Standby, StandbyConfig
from tracking.twist2 import OBS_DIM

DT_S = 0.02
HOLD_TIMEOUT_S = 0.1  # the bridge watchdog's: no accepted command for this long → standby


def _stamp(t: float) -> int:
    return int(1e9 + t * 1e9)


def _tilt(state: RobotState) -> float:
    return float(np.arccos(np.clip(mat_from_quat(state.imu_quat)[2, 2], -1, 1)))


def _without_base(state: RobotState) -> RobotState:
    """What the real G1 reports: no base pose."""
    return dataclasses.replace(state, base_pos_m=None, base_quat=None, base_lin_vel=None)


@dataclass
class Handover:
    """Figures of one controller stop and standby takeover (ticks of ``DT_S``)."""

    last_controller: JointCommand
    standby_cmds: list[JointCommand]
    ticks_to_standby: int  # from the controller's last command to the standby's first
    height_m: np.ndarray  # base height at each tick from the stop on
    tilt_rad: np.ndarray
    observe_s: np.ndarray
    step_s: np.ndarray
    fault: str | None


def run_handover(
    robot: MujocoSimRobot,
    name: str,
    stop_at_s: float,
    standby: Standby,
    standby_s: float,
    base_pose: bool = True,
    core: ControllerCore | None = None,
    warm: bool = True,
) -> Handover:
    """Controller drives motion ``name`` until ``stop_at_s``, then the standby for ``standby_s``
    [s].

    The bridge side as the standby sees it: ``observe`` each tick while commands arrive,
    ``engage`` once none arrived for ``HOLD_TIMEOUT_S``, then ``step`` each tick.
    ``base_pose`` False hides the base pose from the standby (the real G1 has none);
    ``warm`` False skips ``observe`` (a standby started cold at the takeover).
    """
    mo = motion(name)
    core = core or ControllerCore(ControllerConfig())
    k_stop = round(stop_at_s / DT_S)
    last: JointCommand | None = None
    k_last = 0
    cmds: list[JointCommand] = []
    k_first = None
    height, tilt, observe_s, step_s = [], [], [], []
    n_standby = round(standby_s / DT_S)
    for k in itertools.count():
        t = k * DT_S
        state = robot.read_state()
        seen = state if base_pose else _without_base(state)
        if k < k_stop:
            core.push_reference(mo.at(t, stamp_ns=_stamp(t), seq=k))
            cmd, _ = core.tick(state, stamp_ns=_stamp(t))
            if cmd is not None:
                robot.send_command(cmd)
                last, k_last = cmd, k
            if warm:
                standby.observe(seen, last)
                observe_s.append(standby.step_s)
        elif (k - k_last) * DT_S >= HOLD_TIMEOUT_S - 1e-9:
            assert last is not None  # the controller commanded before k_stop
            if not standby.engaged:
                standby.engage(seen, last.q_des)
            cmd = standby.step(seen)
            if cmd is None:
                break
            step_s.append(standby.step_s)
            k_first = k if k_first is None else k_first
            robot.send_command(cmd)
            cmds.append(cmd)
        robot.advance(DT_S)
        if k >= k_stop:
            after = robot.read_state()
            assert after.base_pos_m is not None
            height.append(float(after.base_pos_m[2]))
            tilt.append(_tilt(after))
        if len(cmds) == n_standby:
            break
    assert last is not None
    return Handover(
        last,
        cmds,
        -1 if k_first is None else k_first - k_last,
        np.array(height),
        np.array(tilt),
        np.array(observe_s),
        np.array(step_s),
        standby.fault,
    )


@pytest.fixture(scope="module")
def standby() -> Standby:
    return Standby(StandbyConfig())


@pytest.mark.parametrize(
    "name, stop_at_s, base_pose",
    [
        ("stand", 4.0, True),
        ("walk", 3.0, False),  # mid-stride, without a base pose (the real G1's case)
        ("reach", 2.5, True),  # mid-way through the left reach
    ],
)
def test_standby_keeps_the_g1_standing_after_the_controller_stops(
    standby, name, stop_at_s, base_pose
):
    standby.disengage()
    standby.tracker.reset()
    with MujocoSimRobot(SimConfig(mode="lockstep", table=False)) as robot:
        h = run_handover(robot, name, stop_at_s, standby, 10.0, base_pose=base_pose)
    assert h.last_controller.mode == "active"
    assert h.fault is None and len(h.standby_cmds) == round(10.0 / DT_S)
    assert h.ticks_to_standby == round(HOLD_TIMEOUT_S / DT_S)
    assert (
        h.height_m.min() > 0.6 and h.tilt_rad[-50:].max() < 0.2
    )  # standing at the end, never fell
    first = h.standby_cmds[0]
    assert first.source == first.mode == STANDBY_SOURCE
    assert np.abs(first.q_des - h.last_controller.q_des).max() < 0.15  # no jump at the takeover
    q = np.array([c.q_des for c in h.standby_cmds])
    assert np.abs(np.diff(q, axis=0)).max() <= standby.cfg.max_step_rad + 1e-9
    np.testing.assert_array_equal(first.kp, standby.tracker.kp)


def test_observe_keeps_the_tracker_warm_so_the_takeover_is_smoother(standby):
    steps = {}
    for warm in (True, False):
        standby.disengage()
        standby.tracker.reset()
        with MujocoSimRobot(SimConfig(mode="lockstep", table=False)) as robot:
            h = run_handover(robot, "reach", 2.5, standby, 0.1, warm=warm)
        steps[warm] = np.abs(h.standby_cmds[0].q_des - h.last_controller.q_des).max()
    assert steps[True] < steps[False]


def test_a_restarted_controller_ramps_in_from_the_standby_pose(standby):
    standby.disengage()
    standby.tracker.reset()
    mo = motion("stand")
    with MujocoSimRobot(SimConfig(mode="lockstep", table=False)) as robot:
        h = run_handover(robot, "stand", 3.0, standby, 3.0)
        assert h.fault is None
        core = ControllerCore(ControllerConfig())  # the restarted process
        modes, heights, first = [], [], None
        for k in range(round(6.0 / DT_S)):
            t = 10.0 + k * DT_S
            state = robot.read_state()
            core.push_reference(mo.at(t, stamp_ns=_stamp(t), seq=k))
            cmd, info = core.tick(state, stamp_ns=_stamp(t))
            if (
                cmd is not None and standby.engaged
            ):  # the bridge hands back on the first accepted command
                standby.disengage()
                first = (cmd, np.array(state.q))
            if standby.engaged:
                cmd = standby.step(state)
                assert cmd is not None
            else:
                standby.observe(state, cmd)
            assert cmd is not None
            robot.send_command(cmd)
            robot.advance(DT_S)
            modes.append(info.mode.value)
            base = robot.read_state().base_pos_m
            assert base is not None
            heights.append(float(base[2]))
    assert first is not None and first[0].mode == "ramp"
    assert np.abs(first[0].q_des - first[1]).max() < 0.05  # the ramp starts at the measured pose
    assert modes[-1] == "active" and min(heights) > 0.6


def _broken_policy(path, kind: str) -> str:
    """A TWIST2-shaped ONNX file (1432 inputs) whose output is NaN or has 5 values, not 29."""
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, OBS_DIM])
    n = 29 if kind == "nan" else 5
    out = helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, n])
    take = helper.make_node("Slice", ["obs", "starts", "ends", "axes"], ["head"])
    nodes = [take, helper.make_node("Mul", ["head", "nan"], ["action"])]
    inits = [
        helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
        helper.make_tensor("ends", TensorProto.INT64, [1], [n]),
        helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
        helper.make_tensor("nan", TensorProto.FLOAT, [1], [float("nan") if kind == "nan" else 1.0]),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "broken", [obs], [out], inits),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    onnx.save(model, str(path))
    return str(path)


def test_step_returns_none_so_the_bridge_damps(standby, tmp_path):
    standby.disengage()
    with MujocoSimRobot(SimConfig(mode="lockstep", table=False)) as robot:
        state = robot.read_state()
    q_des = np.array(state.q)

    # disabled: no tracker is loaded, nothing is ever commanded
    off = Standby(StandbyConfig(enabled=False))
    off.observe(state, None)
    off.engage(state, q_des)
    assert off.tracker is None and off.step(state) is None and off.fault == "disabled"

    # the robot is already falling: tilted, or the pelvis low
    pitch = 1.2
    tilted = dataclasses.replace(
        state, imu_quat=np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])
    )
    low = dataclasses.replace(state, base_pos_m=np.array([0.0, 0.0, 0.25]))
    for fallen in (tilted, _without_base(tilted), low):
        standby.engage(fallen, q_des)
        assert standby.step(fallen) is None and standby.fault == "fall"
        assert standby.step(state) is None  # latched until the next engage
    standby.engage(state, q_des)
    assert standby.step(state) is not None and standby.fault is None
    standby.disengage()
    assert standby.step(state) is None  # not engaged: nothing

    # the tracker fails: non-finite output, or it raises (here: a wrong output size)
    for kind, fault in (("nan", "nonfinite"), ("short", "tracker_error")):
        broken = Standby(StandbyConfig(policy_path=_broken_policy(tmp_path / f"{kind}.onnx", kind)))
        broken.observe(state, None)
        assert broken.observe_errors == (kind == "short")
        broken.engage(state, q_des)
        assert broken.step(state) is None and broken.fault == fault

    # inference too slow, tick after tick
    slow = Standby(StandbyConfig(max_step_s=1e-9, slow_ticks=3))
    slow.engage(state, q_des)
    assert [slow.step(state) is None for _ in range(3)] == [
        False,
        False,
        True,
    ] and slow.fault == "slow"


def test_config_errors_name_the_valid_range():
    with pytest.raises(ConfigError, match="handover_s"):
        StandbyConfig(handover_s=-0.1)
    with pytest.raises(ConfigError, match="slow_ticks"):
        StandbyConfig(slow_ticks=0)
