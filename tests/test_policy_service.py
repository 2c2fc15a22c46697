"""The inference service over a real Zenoh router: chunks published, stale refusal."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
import torch

from common.bus import Bus
from common.errors import ConfigError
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
            state_pub.put(_state(self.q, t))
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


def _state(q: np.ndarray, stamp_ns: int) -> RobotState:
    """A still robot state of the 36-D configuration ``q``, its base pose included."""
    return RobotState(
        stamp_ns=stamp_ns,
        q=q[7:],
        dq=np.zeros(29),
        tau=np.zeros(29),
        imu_quat=q[3:7],
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
        base_pos_m=q[:3],
        base_quat=q[3:7],
    )


def _standing_frame(side: str, stamp_ns: int) -> CameraFrame:
    ok, jpg = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
    return CameraFrame(stamp_ns=stamp_ns, side=side, width=64, height=64, data=jpg.tobytes())


def test_a_warmed_up_service_predicts_what_a_cold_one_does(fk):
    """The warm-up's prediction draws from its own generator: a service warmed up predicts,
    for the same observation, the chunk of one that was not."""
    from common.kinematics import G1Kinematics

    q = G1Kinematics().standing_configuration()
    t = 5_000_000_000
    state = _state(q, t)
    chunks = []
    for warm in (False, True):
        cfg = ServiceConfig(executed_steps=4, max_obs_age_s=0.5)
        service = PolicyService(cfg, policy=tiny_policy(), fk=fk, clock=lambda: t)
        if warm:
            service.warm_up()
        service.on_state(state)
        chunks.append(
            service.predict(_standing_frame("left", t), _standing_frame("right", t), state)
        )
    cold, warmed = chunks
    np.testing.assert_array_equal(warmed.pos_m, cold.pos_m)
    np.testing.assert_array_equal(warmed.gripper_width_m, cold.gripper_width_m)


def test_chunks_are_decoded_against_the_tracked_reference(tmp_path, fk):
    """The robot leans off its reference (hips pitched, pelvis moved): a chunk that asks to
    stand still targets the reference's keypoints, not the measured ones, and is placed at
    the reference's root; with no reference in effect, at the measured ones."""
    from common.g1 import JOINT_NAMES, layout
    from common.geometry import mat_from_quat, transform
    from common.kinematics import G1Kinematics
    from common.messages import Reference
    from services.policy.train import load_policy
    from tests.test_policy_e2e import write_gentle_checkpoint

    kin = G1Kinematics()
    q_ref = kin.standing_configuration()
    q_meas = q_ref.copy()
    q_meas[:3] += [0.04, -0.02, -0.01]
    for side in ("left", "right"):
        q_meas[7 + JOINT_NAMES.index(f"{side}_hip_pitch_joint")] += 0.12
    t = 5_000_000_000
    state = _state(q_meas, t)
    policy = load_policy(write_gentle_checkpoint(tmp_path / "gentle.pt"), "cpu")
    kps = layout(policy.cfg.num_keypoints)

    def world_targets(chunk):
        pelvis = transform(chunk.pelvis_pos_m, mat_from_quat(chunk.pelvis_quat))
        return (pelvis[None, None] @ transform(chunk.pos_m, mat_from_quat(chunk.quat)))[..., :3, 3]

    def predict(service):
        service.on_state(state)
        return service.predict(_standing_frame("left", t), _standing_frame("right", t), state)

    cfg = ServiceConfig(executed_steps=4, max_obs_age_s=0.5)
    service = PolicyService(cfg, policy=policy, fk=fk, clock=lambda: t)
    service.on_reference(
        Reference(
            stamp_ns=t - 20_000_000, root_pos_m=q_ref[:3], root_quat=q_ref[3:7], joint_pos=q_ref[7:]
        )
    )
    chunk = predict(service)
    ref_kp = kin.keypoint_poses(q_ref, kps)[:, :3, 3]
    meas_kp = kin.keypoint_poses(q_meas, kps)[:, :3, 3]
    assert np.abs(meas_kp[1:3] - ref_kp[1:3]).max() > 0.03  # the feet: the robot leans
    np.testing.assert_allclose(chunk.pelvis_pos_m, q_ref[:3], atol=1e-9)
    assert np.abs(world_targets(chunk) - ref_kp).max() < 0.01
    assert service.stats["measured_frame"] == 0

    fresh = PolicyService(cfg, policy=policy, fk=fk, clock=lambda: t)  # no reference yet
    chunk = predict(fresh)
    np.testing.assert_allclose(chunk.pelvis_pos_m, q_meas[:3], atol=1e-9)
    assert np.abs(world_targets(chunk) - meas_kp).max() < 0.01
    assert fresh.stats["measured_frame"] == 1


def test_the_lower_body_history_is_the_tracked_references_by_default(fk):
    """The policy sees q_low as the training data holds it, the retargeter's: by default the
    joints of the references in effect at the history stamps (interpolated between them),
    not the robot's measured ones, which the ``robot`` source gives."""
    from common.g1 import JOINT_NAMES, LOWER_BODY_INDICES
    from common.kinematics import G1Kinematics
    from common.messages import Reference

    q = G1Kinematics().standing_configuration()[7:]
    knee = JOINT_NAMES.index("left_knee_joint")
    t = 5_000_000_000
    dt_ns = int(round(TINY_POLICY.step_dt_s * 1e9))
    state = RobotState(
        stamp_ns=t,
        q=q,  # measured: the knee at the standing configuration's
        dq=np.zeros(29),
        tau=np.zeros(29),
        imu_quat=np.array([1.0, 0, 0, 0]),
        imu_gyro=np.zeros(3),
        imu_acc=np.zeros(3),
    )

    def reference(stamp_ns, knee_rad):
        joints = q.copy()
        joints[knee] = knee_rad
        return Reference(
            stamp_ns=stamp_ns, root_pos_m=np.zeros(3), root_quat=np.array([1.0, 0, 0, 0]),
            joint_pos=joints,
        )  # fmt: skip

    action_s = 0.02
    histories = {}
    for source in ("reference", "robot"):
        service = PolicyService(
            ServiceConfig(q_low_source=source, max_obs_age_s=0.5),
            policy=tiny_policy(),
            fk=fk,
            calibration=LatencyCalibration(robot_action_s=action_s),
            clock=lambda: t,
        )
        service.on_state(state)
        shift = int(action_s * 1e9)  # a reference takes effect action_s after its stamp
        service.on_reference(reference(t - 3 * dt_ns - shift, 0.2))
        service.on_reference(reference(t - shift, 0.8))
        service.on_reference(reference(t + dt_ns, 5.0))  # not in effect yet
        histories[source] = service.q_low_history(t, state)
    lower = list(LOWER_BODY_INDICES)
    assert histories["reference"].shape == (TINY_POLICY.q_low_history, 15)
    expect = 0.2 + 0.6 * (3 - np.arange(TINY_POLICY.q_low_history)[::-1]) / 3
    np.testing.assert_allclose(histories["reference"][:, lower.index(knee)], expect, atol=1e-9)
    np.testing.assert_allclose(histories["robot"], np.tile(q[lower], (len(expect), 1)), atol=1e-12)
    with pytest.raises(ConfigError, match="q_low_source"):
        ServiceConfig(q_low_source="encoders")  # type: ignore[arg-type]


def test_decoded_targets_stay_where_the_demonstrations_put_each_keypoint(tmp_path, fk):
    """The checkpoint's keypoint box (pelvis frame) widened by ``workspace_margin_m`` bounds
    every decoded target, and the steps moved onto it are counted; a box around where the
    robot stands bounds nothing."""
    from common.g1 import Keypoint, layout
    from common.kinematics import G1Kinematics
    from common.messages import Reference
    from services.policy.train import load_policy
    from tests.test_policy_e2e import write_gentle_checkpoint

    q = G1Kinematics().standing_configuration()
    t = 5_000_000_000
    state = RobotState(
        stamp_ns=t, q=q[7:], dq=np.zeros(29), tau=np.zeros(29), imu_quat=q[3:7],
        imu_gyro=np.zeros(3), imu_acc=np.zeros(3), base_pos_m=q[:3], base_quat=q[3:7],
    )  # fmt: skip
    ref = Reference(stamp_ns=t - 20_000_000, root_pos_m=q[:3], root_quat=q[3:7], joint_pos=q[7:])
    k = TINY_POLICY.num_keypoints
    standing = fk(q[7:])[:, :3, 3]  # (K, 3) where the keypoints stand, in the pelvis frame
    rtcp = layout(k).index(Keypoint.RIGHT_TCP)
    for shift_m, clamped in ((0.0, False), (0.2, True)):
        box = np.stack([standing - 0.05, standing + 0.05], axis=1)
        box[rtcp, :, 0] += shift_m  # the demonstrations' right hand 20 cm further ahead
        path = write_gentle_checkpoint(tmp_path / f"box{shift_m}.pt", keypoint_box=box)
        service = PolicyService(
            ServiceConfig(executed_steps=4, max_obs_age_s=0.5, workspace_margin_m=0.01),
            policy=load_policy(path, "cpu"),
            fk=fk,
            clock=lambda: t,
        )
        service.on_reference(ref)
        service.on_state(state)
        chunk = service.predict(_standing_frame("left", t), _standing_frame("right", t), state)
        pos = np.asarray(chunk.pos_m)
        assert np.all(pos >= box[:, 0] - 0.01 - 1e-12) and np.all(pos <= box[:, 1] + 0.01 + 1e-12)
        assert (service.stats["clamped_steps"] == len(pos)) is clamped
        if clamped:  # moved onto the box's near face, 14 cm short of where it stands
            np.testing.assert_allclose(pos[:, rtcp, 0], standing[rtcp, 0] + 0.14, atol=1e-9)
