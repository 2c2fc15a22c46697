"""benchmarks.task_replay: the lockstep spawn stands the G1's feet on its first reference's,
a live replay's services run the lockstep variants' settings, and one live replay of one
seed runs through the real processes to a well-formed result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import tyro

from benchmarks.task_replay import demonstrate, realtime_profile, realtime_replay, stance_spawn
from bifrost_cli.profiles import program_argv
from common.g1 import Keypoint
from common.kinematics import G1Kinematics
from deploy.bridge import VARIANTS, controller_config, retarget_config
from services.controller import ControllerConfig
from services.retarget.base import make_retargeter
from services.retarget.service import RetargetConfig
from services.retarget.skr import SkrConfig, calibrated_leg_scale

CAUSES = {"", "fall", "out of reach", "missed grasp", "dropped object"}


@pytest.fixture(scope="module")
def demo():
    return demonstrate("pick_place", 0)


def test_the_spawned_g1_stands_on_its_first_references_feet(demo):
    """Spawned at stance_spawn, the simulated G1's feet (its default pose, put on the floor by
    the sim) are centred where the demonstration's first reference has them and as far
    forward; spawned at the reference's root, they are 4.7 cm ahead."""
    from services.robot.mujoco_sim import MujocoSimRobot
    from world.g1_sim import SimConfig

    q0 = (
        make_retargeter(retarget_config("skr_arm", demo.frames[0]).retargeter)
        .retarget(demo.frames[0])
        .q
    )
    kin, feet = G1Kinematics(), (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT)
    wanted = kin.keypoint_poses(q0, feet)[:, :2, 3]

    def spawned_feet(spawn) -> np.ndarray:
        cfg = SimConfig(task="pick_place", task_seed=0, init_base_xy_yaw=spawn)
        with MujocoSimRobot(cfg) as robot:
            s = robot.read_state()
        assert s.base_pos_m is not None and s.base_quat is not None  # the sim reports it
        q = kin.configuration(s.q, s.base_pos_m, s.base_quat)
        return kin.keypoint_poses(q, feet)[:, :2, 3]

    spawned = spawned_feet(stance_spawn(q0))  # the default stance is 1.7 cm wider
    np.testing.assert_allclose(spawned.mean(axis=0), wanted.mean(axis=0), atol=0.005)
    np.testing.assert_allclose(spawned[:, 0], wanted[:, 0], atol=0.005)
    at_root = spawned_feet((float(q0[0]), float(q0[1]), 0.0))
    assert np.all(at_root[:, 0] - wanted[:, 0] > 0.03)


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_live_services_run_the_lockstep_variants_settings(demo, variant):
    profile = realtime_profile("pick_place", 0, demo, variant)
    values = profile.resolved({"ROOT": "/r", "PYTHON": "python", "RUN_DIR": "/r/run"})
    retarget = tyro.cli(RetargetConfig, args=program_argv(profile, "retarget", values))
    controller = tyro.cli(ControllerConfig, args=program_argv(profile, "controller", values))
    lockstep = retarget_config(variant, demo.frames[0])
    assert retarget.retargeter == lockstep.retargeter
    assert (retarget.grip_squeeze_m, retarget.grip_held_below_m) == (
        lockstep.grip_squeeze_m,
        lockstep.grip_held_below_m,
    )
    assert lockstep.grip_squeeze_m > 0
    expected = controller_config(variant)
    assert dataclasses.replace(controller, bus=expected.bus, rt_priority=0) == expected
    assert set(profile.programs) == {"router", "robot", "retarget", "controller", "status"}
    if variant in ("skr", "skr_hold", "skr_arm"):  # SKR at the operator's λ_leg, TCPs level
        skr = retarget.retargeter
        assert isinstance(skr, SkrConfig) and skr.tcp_world_height
        assert skr.leg_scale == calibrated_leg_scale(demo.frames[0])


@pytest.mark.slow
def test_one_live_replay_reports_a_well_formed_result(demo, tmp_path):
    res = realtime_replay("pick_place", 0, demo, "skr_arm", str(tmp_path / "run"))
    assert isinstance(res["success"], bool) and isinstance(res["fell"], bool)
    assert res["cause"] in CAUSES and (res["cause"] == "") == res["success"]
    assert set(res["reach_m"]) == set(res["rise_m"]) == {"bread"}
    assert set(res["errors"]) == {"controller", "retarget", "robot"}
