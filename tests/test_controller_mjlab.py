"""mjlab/BeyondMimic-convention ONNX: metadata drives gains, defaults and scales."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from common.errors import ConfigError
from common.g1 import JOINT_NAMES
from services.capture.synthetic import motion
from services.controller import ControllerConfig
from services.controller.loop import run_lockstep
from services.robot.mujoco_sim import MujocoSimRobot
from tracking import MjlabConfig, make_tracker
from tracking.mjlab_onnx import MjlabOnnxTracker

OBS = [
    "command",
    "motion_anchor_pos_b",
    "motion_anchor_ori_b",
    "base_lin_vel",
    "base_ang_vel",
    "joint_pos",
    "joint_vel",
    "actions",
]
OBS_DIM = 58 + 3 + 6 + 3 + 3 + 29 * 3


def _csv(values) -> str:
    return ",".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in values)


def export(
    path,
    *,
    joint_names=JOINT_NAMES,
    drop: str | None = None,
    obs=OBS,
    obs_dim=OBS_DIM,
    stiffness=None,
) -> dict:
    """A small random MLP exported the way mjlab's exporter does (inputs obs, time_step)."""
    torch.manual_seed(0)

    class Policy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.actor = torch.nn.Sequential(
                torch.nn.Linear(obs_dim, 32), torch.nn.ELU(), torch.nn.Linear(32, 29)
            )

        def forward(self, x, time_step):
            return self.actor(x) * 0.01, time_step * 0

    torch.onnx.export(
        Policy(),
        (torch.zeros(1, obs_dim), torch.zeros(1, 1)),
        str(path),
        input_names=["obs", "time_step"],
        output_names=["actions", "t"],
        opset_version=17,
        dynamo=False,
    )
    rng = np.random.default_rng(0)
    meta = {
        "joint_names": _csv(joint_names),
        "default_joint_pos": _csv([float(x) for x in rng.uniform(-0.2, 0.2, 29)]),
        "joint_stiffness": _csv(
            [float(x) for x in (stiffness if stiffness is not None else rng.uniform(20, 150, 29))]
        ),
        "joint_damping": _csv([float(x) for x in rng.uniform(1, 5, 29)]),
        "action_scale": _csv([float(x) for x in rng.uniform(0.1, 0.5, 29)]),
        "observation_names": _csv(obs),
        "command_names": "motion",
    }
    model = onnx.load(str(path))
    for k, v in meta.items():
        if k != drop:
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return meta


def _parse(s: str) -> np.ndarray:
    return np.array([float(x) for x in s.split(",")])


def test_metadata_drives_gains_defaults_scales(tmp_path):
    path = tmp_path / "policy.onnx"
    meta = export(path)
    tr = make_tracker(MjlabConfig(str(path)))
    assert isinstance(tr, MjlabOnnxTracker)
    np.testing.assert_allclose(tr.kp, _parse(meta["joint_stiffness"]))
    np.testing.assert_allclose(tr.kd, _parse(meta["joint_damping"]))
    np.testing.assert_allclose(tr.default_joint_pos, _parse(meta["default_joint_pos"]))
    np.testing.assert_allclose(tr.action_scale, _parse(meta["action_scale"]))
    assert tr.obs_dim == OBS_DIM
    mo = motion("stand")
    cfg = ControllerConfig(tracker=MjlabConfig(str(path)))
    sent = []
    with MujocoSimRobot(table=False) as robot:
        run_lockstep(
            robot,
            lambda t: mo.at(t, stamp_ns=int(1e9 + t * 1e9)),
            0.3,
            cfg,
            on_tick=lambda k, c, i: sent.append(c),
        )
    cmds = [c for c in sent if c is not None]
    assert cmds
    np.testing.assert_allclose(cmds[-1].kp, tr.kp, rtol=1e-6)  # the metadata gains reach the robot


def test_reordered_joints_are_refused_or_permuted(tmp_path):
    path = tmp_path / "policy.onnx"
    names = list(JOINT_NAMES)
    names[0], names[6] = names[6], names[0]
    stiffness = np.arange(29, dtype=float) + 10
    export(path, joint_names=names, stiffness=stiffness)
    with pytest.raises(ConfigError, match="SDK order has 'left_hip_pitch_joint'"):
        make_tracker(MjlabConfig(str(path)))
    tr = make_tracker(MjlabConfig(str(path), allow_reorder=True))
    assert tr.kp[0] == pytest.approx(16.0) and tr.kp[6] == pytest.approx(10.0)


@pytest.mark.parametrize(
    "drop", ["joint_names", "joint_stiffness", "action_scale", "observation_names"]
)
def test_missing_metadata_key_is_a_clear_error(tmp_path, drop):
    path = tmp_path / "policy.onnx"
    export(path, drop=drop)
    with pytest.raises(ConfigError, match=f"lacks ONNX metadata \\['{drop}'\\]"):
        make_tracker(MjlabConfig(str(path)))


def test_unknown_joint_or_term_or_size_mismatch(tmp_path):
    path = tmp_path / "a.onnx"
    export(path, joint_names=["foo_joint"] + list(JOINT_NAMES[1:]))
    with pytest.raises(ConfigError, match="unknown \\['foo_joint'\\]"):
        make_tracker(MjlabConfig(str(path)))
    export(path, obs=OBS + ["height_scan"])
    with pytest.raises(ConfigError, match="unknown observation terms"):
        make_tracker(MjlabConfig(str(path)))
    export(path, obs=OBS[:-1])
    with pytest.raises(ConfigError, match="model takes"):
        make_tracker(MjlabConfig(str(path)))
