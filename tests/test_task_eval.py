"""Closed-loop evaluation (benchmarks/task_eval.py): one short lockstep trial of a tiny
random-weights policy in the pick_place world, through the deployment retarget path,
TWIST2 and the G1 with grippers and wrist cameras. Asserts a well-formed result, that
references and gripper commands reached the robot, and that every chunk was decoded
against the reference the controller tracked (the standing pose of the lead-in, then the
chunks' own); nothing about success. Then the oracle (the demonstration's own chunks)
through the same path: it reaches the bread and succeeds.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.task_eval import (
    CONTROLLER_VARIANT,
    DemonstrationOracle,
    InjectedLatency,
    camera_offsets,
    deployment_args,
    measure,
    realtime_profile,
    realtime_trial,
    trial,
    with_keypoints,
)
from benchmarks.task_replay import RobotPose, demonstrate
from common.errors import ConfigError
from services.policy.train import load_policy
from tests.test_policy_e2e import write_gentle_checkpoint


@pytest.mark.parametrize("reference_cameras", [False, True])
def test_one_short_trial_reaches_the_robot(tmp_path, reference_cameras):
    policy = load_policy(write_gentle_checkpoint(tmp_path / "tiny.pt"), "cpu")
    demo = demonstrate("pick_place", 0)
    r = trial(
        "pick_place",
        0,
        policy,
        demo,
        max_s=2.0,
        executed_steps=8,
        reference_cameras=reference_cameras,
    )
    assert isinstance(r["success"], bool) and isinstance(r["fell"], bool)
    assert r["success"] or r["cause"]  # a failure names its cause
    assert set(r["reach_m"]) == {"bread"} and set(r["rise_m"]) == {"bread"}
    assert r["chunks"] >= 2 and len(r["latency_ms"]) >= 2
    assert all(v > 0 for v in r["latency_ms"])
    # The chunk steps became references the controller tracked and gripper commands.
    assert r["references"] > 0 and r["robot_commands"] > 0
    assert r["gripper_commands"] > 0
    assert r["measured_frame"] == 0
    np.testing.assert_allclose(r["gripper_ctrl_m"], r["gripper_command_m"], atol=1e-4)
    # The robot's cameras against the reference's: measured from the robot's own pose, the
    # same whichever pose the views are rendered at.
    assert set(r["camera_error"]) == {"deg", "cm"}
    assert 0.0 < r["camera_error"]["deg"] < 90.0 and 0.0 < r["camera_error"]["cm"] < 50.0


def test_camera_offsets_of_a_robot_turned_about_its_base():
    """A robot turned by 10 deg about the vertical through its base: each wrist camera turns
    by 10 deg and moves by the chord 2 r sin(5 deg), r its horizontal distance from that
    axis; the same pose gives zeros."""
    import mujoco

    from common.g1 import DEFAULT_JOINT_POS
    from services.robot.mujoco_sim import MujocoSimRobot
    from world.g1_sim import SimConfig

    with MujocoSimRobot(SimConfig(task="pick_place", task_seed=0)) as robot:
        m = robot.model
        assert m is not None  # connected
        a, b = mujoco.MjData(m), mujoco.MjData(m)
        q = np.concatenate([[0.1, -0.2, 0.78, 1.0, 0.0, 0.0, 0.0], DEFAULT_JOINT_POS])
        pose = RobotPose(m)
        pose.set(a, q)
        pose.set(b, q)
        np.testing.assert_allclose(camera_offsets(m, a, b), 0.0, atol=1e-6)
        turned = q.copy()
        turned[3:7] = [np.cos(np.radians(5.0)), 0.0, 0.0, np.sin(np.radians(5.0))]
        pose.set(b, turned)
        off = camera_offsets(m, a, b)
        for i, side in enumerate(("left", "right")):
            r = np.linalg.norm(a.cam_xpos[m.camera(f"{side}_wrist").id][:2] - q[:2])
            assert off[i, 0] == pytest.approx(10.0, abs=1e-6)
            assert off[i, 1] == pytest.approx(100.0 * 2.0 * r * np.sin(np.radians(5.0)), rel=1e-6)


@pytest.mark.parametrize("frame", ["keypoint", "pelvis"])
def test_oracle_succeeds(frame):
    """The demonstration's own chunks through the deployment path, in either action frame
    (decoded as the policy service decodes a policy's of that frame): pick_place seed 0 is
    done within 9 s, standing, with no chunk refused, the hand having come within 5 cm of
    the bread."""
    demo = demonstrate("pick_place", 0)
    r = trial("pick_place", 0, DemonstrationOracle(demo, action_frame=frame), demo, max_s=9.0)
    assert not r["fell"] and not r["refused"]
    assert r["chunks"] >= 2 and r["measured_frame"] == 0
    assert r["reach_m"]["bread"] < 0.05
    assert r["success"], r["cause"]


def test_measure_runs_the_oracle_in_the_frame_asked():
    """``--oracle-action-frame pelvis``: measure's oracle encodes its chunks in the pelvis
    frame (an unknown frame is refused by the oracle's policy config) and succeeds on
    seed 0."""
    r = measure("pick_place", None, 1, 0, max_s=9.0, oracle_action_frame="pelvis")
    assert r["oracle"] and r["n"] == 1 and r["success"] == 1.0 and r["falls"] == 0
    with pytest.raises(ConfigError, match="action_frame"):
        measure("pick_place", None, 1, 0, max_s=1.0, oracle_action_frame="world")  # type: ignore[arg-type]


def test_k5_ablation_shows_the_oracle_five_of_seven_keypoints():
    """The k5 ablation's demonstration is the K7 capture's first five keypoints (pelvis,
    feet, TCPs), and its oracle predicts K5 chunks; a K5 task has no k5 ablation."""
    demo = demonstrate("under_table", 0)
    k5 = with_keypoints(demo, 5)
    assert len(demo.frames[0].pos_m) == 7 and len(k5.frames[0].pos_m) == 5
    np.testing.assert_array_equal(k5.frames[-1].pos_m, demo.frames[-1].pos_m[:5])
    oracle = DemonstrationOracle(k5)
    chunk = oracle.sample(None, None, t_obs_ns=oracle.start_ns)
    assert oracle.cfg.num_keypoints == 5
    assert chunk.shape == (1, oracle.cfg.horizon, 5 * 9 + 2)
    with pytest.raises(ValueError, match="K7 task"):
        measure("pick_place", None, seeds=1, ablations=("k5",))


def test_latency_matching_sends_each_step_its_latency_early():
    """Camera and action latencies of 0.1 s injected: matched, each chunk's time origin is
    the photon time and its steps are sent 0.1 s early, so (0.1 + 0.1) / (1/30 s) = 6 more
    past steps per chunk are dropped than unmatched; the references reach the robot in both."""
    demo = demonstrate("pick_place", 0)
    runs = {
        matched: trial(
            "pick_place",
            0,
            DemonstrationOracle(demo),
            demo,
            max_s=3.0,
            latency=InjectedLatency(0.1, 0.1, matched),
        )
        for matched in (True, False)
    }
    for r in runs.values():
        assert not r["fell"] and r["chunks"] >= 4 and r["robot_commands"] > 0
    extra = runs[True]["dropped_steps"] - runs[False]["dropped_steps"]
    assert 5 * runs[True]["chunks"] <= extra <= 7 * runs[True]["chunks"]
    with pytest.raises(ValueError, match="own calibration"):
        trial(
            "pick_place",
            0,
            DemonstrationOracle(demo),
            demo,
            calibration="x.json",
            latency=InjectedLatency(0.1),
        )


def test_the_live_trials_services_run_the_lockstep_trials_settings():
    """The live profile is sim-deploy without its policy program (the trial runs the policy
    service), and its programs parse to the lockstep trial's settings: the robot and its
    wrist cameras in the same task instance, the robot at the lockstep spawn, the cameras
    at the policy's image size, the deployment retarget service and the skr_arm
    controller."""
    import dataclasses

    import tyro

    from bifrost_cli.profiles import get_profile, program_argv
    from deploy.bridge import controller_config
    from services.controller import ControllerConfig
    from services.retarget.service import RetargetConfig
    from services.robot.cameras import CamerasConfig
    from services.robot.service import RobotServiceConfig

    spawn = (0.1, -0.05, 0.2)
    profile = realtime_profile("pick_place", 7, spawn, "skr", 5, 96)
    assert set(profile.programs) == set(get_profile("sim-deploy").programs) - {"policy"}
    values = profile.resolved({"ROOT": "/r", "PYTHON": "python", "RUN_DIR": "/r/run"})

    def parsed(cls, name):
        return tyro.cli(cls, args=program_argv(profile, name, values))

    sim = parsed(RobotServiceConfig, "robot").robot
    assert (sim.task, sim.task_seed, sim.mode) == ("pick_place", 7, "realtime")
    np.testing.assert_allclose(sim.init_base_xy_yaw, spawn)
    scene = parsed(CamerasConfig, "cameras").camera
    assert (scene.sim.task, scene.sim.task_seed, scene.size_px) == ("pick_place", 7, 96)
    retarget = parsed(RetargetConfig, "retarget")
    lockstep = tyro.cli(RetargetConfig, args=list(deployment_args("skr", 5)))
    assert dataclasses.replace(retarget, bus=lockstep.bus, rt_priority=0) == dataclasses.replace(
        lockstep, rt_priority=0
    )
    assert retarget.mode == "deployment"
    controller = parsed(ControllerConfig, "controller")
    expected = controller_config(CONTROLLER_VARIANT)
    assert dataclasses.replace(controller, bus=expected.bus, rt_priority=0) == expected


def test_a_live_trial_whose_stack_fails_is_counted_and_the_run_goes_on(tmp_path):
    """A stack that cannot start (its run directory is another supervisord's, alive) makes
    the seed's live trial ``live run failed``; the lockstep figures of the run are whole."""
    import os

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "supervisord.pid").write_text(str(os.getpid()))
    r = measure(
        "pick_place",
        None,
        1,
        0,
        max_s=1.0,
        oracle_action_frame="pelvis",
        realtime_run_dir=str(run_dir),
    )
    assert r["realtime_success"] == 0.0 and r["realtime_causes"] == {"live run failed": 1}
    assert r["realtime_reach_m_median"] == {} and r["realtime_latency_ms"] is None
    assert set(r["reach_m_median"]) == {"bread"} and r["latency_ms"] is not None


@pytest.mark.slow
def test_one_live_trial_of_the_oracle_reaches_the_bread(tmp_path):
    """The oracle live over the bus (realtime_trial) for 4 s: the policy service's chunks
    were decoded against the standing reference published on the bus (none against the
    measured keypoints), crossed the retarget service and the controller, and brought the
    hand within 6 cm of the bread."""
    demo = demonstrate("pick_place", 0)
    oracle = DemonstrationOracle(demo, action_frame="pelvis")
    r = realtime_trial("pick_place", 0, oracle, demo, str(tmp_path / "run"), max_s=4.0)
    assert isinstance(r["success"], bool) and not r["fell"]
    assert r["success"] or r["cause"]
    assert r["chunks"] >= 2 and len(r["latency_ms"]) >= 2
    assert all(v > 0 for v in r["latency_ms"])
    assert r["measured_frame"] == 0
    assert set(r["errors"]) == {"controller", "retarget", "robot"}
    assert r["reach_m"]["bread"] < 0.06
