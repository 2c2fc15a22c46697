"""benchmarks.task_replay: a live replay's services run the lockstep variants' settings, and
one live replay of one seed runs through the real processes to a well-formed result."""

from __future__ import annotations

import dataclasses

import pytest
import tyro

from benchmarks.task_replay import demonstrate, realtime_profile, realtime_replay
from bifrost_cli.profiles import program_argv
from deploy.bridge import VARIANTS, controller_config, retarget_config
from services.controller import ControllerConfig
from services.retarget.service import RetargetConfig
from services.retarget.skr import SkrConfig, calibrated_leg_scale

CAUSES = {"", "fall", "out of reach", "missed grasp", "dropped object"}


@pytest.fixture(scope="module")
def demo():
    return demonstrate("pick_place", 0)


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
