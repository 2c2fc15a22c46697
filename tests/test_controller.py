"""Controller in lockstep with the real MuJoCo G1: TWIST2 stands and walks, PD baseline, drift
correction."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import AssetError, ConfigError
from common.messages import Reference
from services.capture.synthetic import motion
from services.controller import ControllerConfig, DriftConfig
from services.controller.loop import ControllerCore, run_lockstep
from services.robot.mujoco_sim import MujocoSimRobot
from tracking import PassThroughConfig, Twist2Config, make_tracker
from tracking.reference import ReferenceWindow
from tracking.twist2 import OBS_DIM, Twist2Tracker, mimic_obs


def _ref_fn(mo):
    return lambda t: mo.at(t, stamp_ns=int(1e9 + t * 1e9), seq=int(round(t * 50)))


def test_reference_window_finite_differences():
    w = ReferenceWindow(span=1)
    yaw_rate, v = 0.5, 0.3
    for k in range(3):
        t = 0.02 * k
        yaw = yaw_rate * t
        w.push(
            Reference(
                stamp_ns=int(1e9 + t * 1e9),
                root_pos_m=np.array([v * t, 0, 0.78]),
                root_quat=np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
                joint_pos=np.zeros(29),
            )
        )
    tgt = w.target()
    assert tgt is not None
    np.testing.assert_allclose(tgt.root_lin_vel_w, [v, 0, 0], atol=1e-9)
    np.testing.assert_allclose(tgt.root_ang_vel_w, [0, 0, yaw_rate], atol=1e-9)
    m = mimic_obs(tgt)
    assert m.shape == (35,)
    assert m[2] == pytest.approx(0.78) and m[5] == pytest.approx(yaw_rate)
    np.testing.assert_allclose(
        m[:2], [v * np.cos(yaw), -v * np.sin(yaw)], atol=1e-9
    )  # in the root frame


def test_twist2_observation_layout():
    tr = Twist2Tracker()
    with MujocoSimRobot() as robot:
        s = robot.read_state()
        tgt = ReferenceWindow()
        tgt.push(motion("stand").at(0.0, stamp_ns=1))
        target = tgt.target()
        assert target is not None
        obs1 = tr.observation(s, target)
        obs2 = tr.observation(s, target)
    assert obs1.shape == (OBS_DIM,) == (1432,)
    np.testing.assert_array_equal(obs1[127 : 127 * 10], 0)  # history: zeros at start
    np.testing.assert_array_equal(
        obs2[127 * 10 : 127 * 11], obs1[:127]
    )  # newest history slot = last obs
    np.testing.assert_array_equal(obs1[-35:], obs1[:35])  # mimic(t) appended


def test_tracker_registry_errors():
    with pytest.raises(ConfigError, match=r"available trackers: mjlab \(MjlabConfig\), pd"):
        make_tracker(ControllerConfig())
    with pytest.raises(AssetError, match="not found"):
        make_tracker(Twist2Config(policy_path="/nonexistent.onnx"))
    assert make_tracker(PassThroughConfig()).name == "pd"


def test_twist2_walks_2m_lockstep_and_drift_correction_helps():
    mo = motion("walk")
    res = {}
    for drift in (False, True):
        cfg = ControllerConfig(drift=DriftConfig(enabled=drift))
        with MujocoSimRobot(table=False) as robot:
            r = run_lockstep(robot, _ref_fn(mo), mo.duration_s + 0.5, cfg)
            final_pos = robot.read_state().base_pos_m
            assert final_pos is not None
            final_x = final_pos[0]
        s = r.summary()
        assert not s["fell"] and s["final_mode"] == "active"
        assert s["mean_joint_error_rad"] < 0.1
        assert final_x > 1.5  # walked forward most of the 2 m
        res[drift] = s
    assert res[True]["final_root_error_m"] < res[False]["final_root_error_m"]
    assert res[True]["final_yaw_error_rad"] < res[False]["final_yaw_error_rad"]


def test_twist2_crouches_to_pelvis_height_near_055():
    mo = motion("crouch")
    with MujocoSimRobot(table=False) as robot:
        r = run_lockstep(
            robot, _ref_fn(mo), mo.duration_s, ControllerConfig(drift=DriftConfig(enabled=True))
        )
    s = r.summary()
    assert not s["fell"] and s["min_base_height_m"] < 0.62


def test_pd_passthrough_baseline_sends_the_reference_and_has_no_balance():
    """The honest baseline: q_des is the reference; without balance the G1 falls (measured)."""
    mo = motion("stand")
    sent = []
    with MujocoSimRobot(table=False) as robot:
        r = run_lockstep(
            robot,
            _ref_fn(mo),
            6.0,
            ControllerConfig(tracker=PassThroughConfig(), start_blend_s=0.0),
            on_tick=lambda k, cmd, info: sent.append((info.mode.value, cmd)),
        )
    active = [c for m, c in sent if m == "active"]
    assert active
    np.testing.assert_allclose(active[0].q_des, mo.sample(0.0)[2], atol=1e-9)
    assert r.fell and r.modes[-1] in ("hold", "damping")


def test_stale_reference_holds_within_3_ticks_and_stands_until_it_returns():
    """The reference stops for three hold timeouts: hold within 3 ticks, the tracker keeps
    the G1 standing on the held reference (no damping, no fall), and the returning
    reference ramps it back to active."""
    mo = motion("stand")
    cfg = ControllerConfig()
    cfg = ControllerConfig(safety=type(cfg.safety)(ramp_s=0.2, hold_timeout_s=0.5))
    stop_at, resume_at = 1.5, 3.0
    with MujocoSimRobot(table=False) as robot:
        core = ControllerCore(cfg)
        r = run_lockstep(
            robot,
            lambda t: _ref_fn(mo)(t) if t < stop_at or t >= resume_at else None,
            4.0,
            cfg,
            core=core,
        )
    k_last = int(round(stop_at / cfg.dt_s)) - 1
    k_hold = next(k for k, m in enumerate(r.modes) if k > k_last and m == "hold")
    assert k_hold - k_last <= 3
    k_resume = int(round(resume_at / cfg.dt_s))
    assert set(r.modes[k_hold:k_resume]) == {"hold"}  # 1.5 s = 3 timeouts, standing
    assert "damping" not in r.modes[k_hold:]
    assert not r.fell and r.modes[-1] == "active"
