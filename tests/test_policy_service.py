"""The inference service over a real Zenoh router: chunks published, stale refusal."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
import torch

from common.bus import Bus
from common.messages import CameraFrame, RobotState, now_ns
from common.topics import ACTION_CHUNK, HEARTBEAT, ROBOT_CAMERA, ROBOT_STATE
from services.policy.config import ServiceConfig
from services.policy.diffusion import DiffusionPolicy
from services.policy.latency import LatencyCalibration
from services.policy.service import PolicyService, robot_fk
from tests.samples import TINY_POLICY

torch.set_num_threads(1)


def tiny_policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    return DiffusionPolicy(TINY_POLICY).eval()


class FakeRobot(threading.Thread):
    """Publishes robot wrist images and robot state like the simulated robot does."""

    def __init__(self, bus_config, image_age_s: float = 0.0):
        super().__init__(daemon=True)
        self.bus = Bus(bus_config, "robot")
        self.image_age_s = image_age_s
        self.stop = threading.Event()
        from common.kinematics import G1Kinematics

        self.q = G1Kinematics().standing_configuration()

    def run(self):
        pubs = {s: self.bus.publisher(ROBOT_CAMERA, side=s) for s in ("left", "right")}
        state_pub = self.bus.publisher(ROBOT_STATE)
        ok, jpg = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
        while not self.stop.is_set():
            t = now_ns()
            state_pub.put(
                RobotState(
                    stamp_ns=t,
                    q=self.q[7:],
                    dq=np.zeros(29),
                    tau=np.zeros(29),
                    imu_quat=self.q[3:7],
                    imu_gyro=np.zeros(3),
                    imu_acc=np.zeros(3),
                    base_pos_m=self.q[:3],
                    base_quat=self.q[3:7],
                )
            )
            stamp = t - int(self.image_age_s * 1e9)
            for side, pub in pubs.items():
                pub.put(
                    CameraFrame(stamp_ns=stamp, side=side, width=64, height=64, data=jpg.tobytes())
                )
            self.stop.wait(0.02)
        self.bus.close()


@pytest.fixture(scope="module")
def fk():
    return robot_fk(5)


def run_service(bus_config, fk, image_age_s, wait_for):
    robot = FakeRobot(bus_config, image_age_s)
    cfg = ServiceConfig(bus=bus_config, executed_steps=4, max_obs_age_s=0.5)
    service = PolicyService(
        cfg, policy=tiny_policy(), fk=fk, calibration=LatencyCalibration(robot_action_s=0.05)
    )
    got = {"chunks": [], "beats": []}
    done = threading.Event()
    with Bus(bus_config, "observer") as obs:

        def on_chunk(m):
            got["chunks"].append(m)
            done.set() if wait_for == "chunk" else None

        def on_beat(m):
            got["beats"].append(m)
            if wait_for == "stale" and m.state == "stale" and "by stamp" in m.last_error:
                done.set()

        obs.subscriber(ACTION_CHUNK, callback=on_chunk)
        obs.subscriber(HEARTBEAT, callback=on_beat, service="policy")
        robot.start()
        stop = threading.Event()
        th = threading.Thread(target=service.run, args=(stop,), daemon=True)
        th.start()
        done.wait(60)
        stop.set()
        th.join(30)
        robot.stop.set()
        robot.join(10)
    return got, service


def test_service_publishes_decoded_scheduled_chunks(bus_config, fk):
    got, service = run_service(bus_config, fk, image_age_s=0.0, wait_for="chunk")
    assert got["chunks"], f"no chunk; heartbeats: {[b.last_error for b in got['beats']][-3:]}"
    chunk = got["chunks"][0]
    n = chunk.pos_m.shape[0]
    assert 1 <= n <= 48 and chunk.pos_m.shape == (n, 5, 3) and chunk.quat.shape == (n, 5, 4)
    assert chunk.gripper_width_m.shape == (n, 2)
    dt = 1e9 / 30
    # Step stamps: due times t_obs + (h+1) dt, sent 50 ms early (robot action latency); past ones
    # dropped.
    h = np.round((chunk.step_stamps_ns - chunk.stamp_ns + 50_000_000) / dt) - 1
    assert np.all(np.diff(h) == 1) and h[-1] == 47
    assert np.allclose(chunk.step_stamps_ns, chunk.stamp_ns + (h + 1) * dt - 50_000_000, atol=2)
    from common.kinematics import G1Kinematics

    assert np.allclose(
        chunk.pelvis_pos_m, G1Kinematics().standing_configuration()[:3]
    )  # the sim's base
    assert np.isfinite(chunk.pos_m).all()


def test_service_refuses_stale_observation_with_reason(bus_config, fk):
    got, service = run_service(bus_config, fk, image_age_s=2.0, wait_for="stale")
    stale = [b for b in got["beats"] if b.state == "stale" and "by stamp" in b.last_error]
    assert stale, f"heartbeats: {[(b.state, b.last_error) for b in got['beats']]}"
    assert "refused" in stale[-1].last_error and "left image" in stale[-1].last_error
    assert "stale" in stale[-1].last_error and stale[-1].errors.get("StaleError", 0) >= 1
    assert not got["chunks"] and service.stats["chunks"] == 0
