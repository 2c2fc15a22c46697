"""The robot-free task demonstrator: physical demonstrations in the demonstrator's world, and
the ``task`` capture source over a real bus, through SKR, into the recorder."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from benchmarks.harness import service_on_bus
from common.bus import Bus
from common.errors import ConfigError
from common.messages import KeypointFrame, decode
from common.topics import GRIPPER, KEYPOINTS, REFERENCE, WRIST_CAMERA
from services.capture.demonstrator import GRIP_OPEN_M
from services.capture.service import CaptureConfig, run
from services.capture.task import TaskConfig, TaskDemo
from services.capture.task_scripts import script_for
from services.recorder.background import RecorderThread
from services.recorder.reader import read_recording
from services.recorder.service import RecorderConfig
from world.tasks import available_tasks


@pytest.mark.parametrize("task", available_tasks())
def test_demonstrator_does_each_task(task):
    """Two seeds per task, lockstep: the predicate is false before and true after."""
    for seed in (0, 1):
        demo = TaskDemo(task, seed, 7)
        assert not demo.success(), f"{task} seed {seed}: done before the demonstration"
        assert demo.run(), f"{task} seed {seed}: the demonstrator failed"


def test_the_held_object_moves_with_the_gripper_and_an_open_one_leaves_it():
    """The success is the grasp's: the bread rises with the closed gripper, and the same
    script with a gripper that never closes leaves it on the table (predicate false)."""
    demo = TaskDemo("pick_place", 3)
    bread = demo.model.body("bread").id
    z0 = float(demo.data.xpos[bread][2])
    demo.step_to(demo.demo.phase_span_s("lift_right")[1])
    assert demo.data.xpos[bread][2] > z0 + 0.15
    assert demo.widths_m()[1] < GRIP_OPEN_M - 0.005  # the jaws rest on the bread

    script = script_for(demo.task, demo.instance)
    grip = slice(17, 19)  # BodyState.vector(): the widths
    for seg in script.segments:
        seg.start[grip] = seg.end[grip] = GRIP_OPEN_M
    open_hand = TaskDemo("pick_place", 3, script=script)
    assert not open_hand.run()
    assert abs(open_hand.data.xpos[bread][2] - z0) < 0.01


def test_a_recovery_reach_ends_beside_the_pre_grasp_and_corrects_to_it():
    """``recovery_m``: the reach ends 2-4 cm beside the straight script's pre-grasp point, the
    correction brings the TCP back to it before the descent, and the demonstration still
    succeeds; the offset is the instance's (the same seed, the same offset)."""
    straight = TaskDemo("pick_place", 5)
    t_reach = straight.demo.phase_span_s("reach_right")[1]
    pre_grasp = straight.pose_at(t_reach).keypoint_frame(0).pos_m[4]
    offsets = []
    for _ in range(2):
        demo = TaskDemo("pick_place", 5, recovery_m=0.04)
        t_off = demo.demo.phase_span_s("reach_right")[1]
        t_back = demo.demo.phase_span_s("correct_right")[1]
        offsets.append(demo.pose_at(t_off).keypoint_frame(0).pos_m[4] - pre_grasp)
        back = demo.pose_at(t_back).keypoint_frame(0).pos_m[4]
        np.testing.assert_allclose(back, pre_grasp, atol=1e-9)
    np.testing.assert_array_equal(offsets[0], offsets[1])
    assert 0.02 - 1e-9 <= np.linalg.norm(offsets[0][:2]) <= 0.04 + 1e-9
    assert abs(offsets[0][2]) < 1e-9
    assert demo.run()
    with pytest.raises(ConfigError, match="recovery_m"):
        script_for(demo.task, demo.instance, -0.01)


def test_task_config_errors():
    with pytest.raises(ConfigError, match="available tasks"):
        TaskConfig(task="juggle")
    with pytest.raises(ConfigError, match="K7"):
        TaskDemo("under_table", 0, 5)
    assert TaskConfig(task="under_table").layout_size == 7


def test_the_task_source_stands_in_the_first_pose_through_its_lead_in():
    from services.capture.task import TaskSource

    src = TaskSource(TaskConfig(cameras=False, record=False, lead_in_s=1.0))
    src.connect()
    assert src.demo is not None
    first = src.demo.pose_at(0.0).keypoint_frame(0)
    for t_s in (0.0, 0.5, 0.99):  # the lead-in: the first pose, physics waiting
        kps = src.poll(int(t_s * 1e9))[0].msg
        assert isinstance(kps, KeypointFrame)
        np.testing.assert_array_equal(kps.pos_m, first.pos_m)
        assert src.demo.time_s == 0.0
    src.poll(int(1.5e9))
    assert src.demo.time_s == pytest.approx(0.5, abs=0.003)  # then the script plays
    with pytest.raises(ConfigError, match="lead_in_s"):
        TaskConfig(lead_in_s=-1.0)


def test_task_source_through_skr_into_the_recorder(bus_config, router_endpoint, tmp_path):
    """One pick_place demonstration as a capture source: the capture service starts and stops
    the recorder's episode itself; the file holds keypoints, measured widths, both wrist
    images and SKR's references, and its metadata the task, seed, layout and the
    demonstrator's success, which equals a lockstep run of the same seed."""
    seed = 2
    with Bus(bus_config, "observer") as bus:
        with RecorderThread(RecorderConfig(bus=bus_config, out_dir=str(tmp_path))) as rt:
            with service_on_bus(bus, "services.retarget"):
                source = TaskConfig(task="pick_place", seed=seed, camera_hz=10, time_scale=2.0)
                counts = run(CaptureConfig(bus=bus_config, source=source, duration_s=60))
            deadline = time.monotonic() + 10
            while rt.recorder.recording and time.monotonic() < deadline:
                time.sleep(0.05)
    (path,) = rt.files
    rec = read_recording(path)
    meta = rec.metadata_named("bifrost.episode")[0]
    assert (meta["task"], meta["seed"], meta["layout"]) == ("pick_place", str(seed), "K5")
    (end,) = rec.metadata_named("bifrost.episode_end")
    want = TaskDemo("pick_place", seed).run()
    assert end["demo_success"] == json.dumps(want)
    kp = rec.by_topic(KEYPOINTS.key("test"))
    assert len(kp) == counts[KEYPOINTS.key("test")]  # the whole demonstration, from its start
    widths = np.array([decode(m.data).width_m for m in rec.by_topic(GRIPPER.key("test"))])
    assert widths[:, 1].min() < GRIP_OPEN_M - 0.005  # measured: the right jaws held the bread
    for side in ("left", "right"):
        assert rec.by_topic(WRIST_CAMERA.key("test", side=side))
    assert rec.by_topic(REFERENCE.key("test"))
