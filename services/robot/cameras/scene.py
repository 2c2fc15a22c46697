"""The world the simulated wrist cameras see: the robot simulator's own scene.

The scene is the simulator's model, built from the same
:class:`~services.robot.mujoco_sim.SimConfig` as the robot bridge's (task, seed and
grippers included), and posed from the simulator's whole ``qpos`` that each
:class:`~common.messages.RobotState` carries (``sim_qpos``): robot, fingers and every free
object, so objects the robot pushes or grasps move in the images as in the physics. No
physics runs here. The views are the grippers' fisheye wrist cameras
(:class:`world.camera.WristCamera`, the cameras of the demonstrator's handheld grippers),
without the G1's visual meshes: what a wrist camera sees of the robot is its own gripper.

Rendering needs an OpenGL context; headless machines need ``MUJOCO_GL=egl`` before
MuJoCo is first imported (:func:`ensure_gl`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError
from common.messages import RobotState
from services.robot.mujoco_sim import SimConfig

__all__ = ["SIDES", "SceneConfig", "WristCameraScene", "ensure_gl"]

SIDES = ("left", "right")


def ensure_gl() -> None:
    """Select EGL (headless) rendering unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class SceneConfig:
    """What the wrist cameras see.

    Attributes:
        sim: The robot simulator's settings, the bridge's ``robot:mujoco`` ones (the scene
            must be its model: a state whose ``sim_qpos`` does not fit is refused). Needs
            ``grippers``: the cameras are the grippers'.
        size_px: Image width and height [px] (the policy's 224).
        robot_visual: Also draw the G1's visual meshes (several times the cost of a frame).
    """

    sim: SimConfig = field(default_factory=SimConfig)
    size_px: int = 224
    robot_visual: bool = False

    def __post_init__(self) -> None:
        if not 16 <= self.size_px <= 2048:
            raise ConfigError(f"size_px must be in [16, 2048], got {self.size_px}")
        if not self.sim.grippers:
            raise ConfigError("the wrist cameras are the grippers': set sim.grippers")


class WristCameraScene:
    """The simulator's scene; :meth:`set_state` poses it, :meth:`render` draws one camera.

    Args:
        cfg: Scene settings.
    """

    def __init__(self, cfg: SceneConfig = SceneConfig()):
        ensure_gl()
        import mujoco

        from services.robot.mujoco_sim import build_model
        from world.camera import WristCamera
        from world.fisheye import FisheyeLens

        self._mj = mujoco
        self.cfg = cfg
        self.model = build_model(cfg.sim)
        self.data = mujoco.MjData(self.model)
        self._camera = WristCamera(
            self.model, FisheyeLens(size_px=cfg.size_px), robot_visual=cfg.robot_visual
        )

    def set_state(self, state: RobotState) -> None:
        """Pose the whole scene from a simulator's state (``state.sim_qpos``).

        Raises:
            ConfigError: the state carries no ``sim_qpos`` (not a simulator's), or one of
                another model (the bridge's simulator settings differ from ``cfg.sim``).
        """
        qpos = state.sim_qpos
        if qpos is None:
            raise ConfigError(
                f"robot state from {state.source!r} has no sim_qpos; the simulated cameras "
                "render only a simulator's state"
            )
        if len(qpos) != self.model.nq:
            raise ConfigError(
                f"robot state sim_qpos has {len(qpos)} values, this scene's model {self.model.nq}: "
                "give the cameras the robot bridge's simulator settings"
            )
        d = self.data
        d.qpos[:] = qpos
        self._mj.mj_kinematics(self.model, d)
        self._mj.mj_camlight(self.model, d)

    def render(self, side: str) -> np.ndarray:
        """RGB fisheye image (size, size, 3) uint8 of the ``side`` wrist camera."""
        if side not in SIDES:
            raise ConfigError(
                f"camera side {side!r} does not exist; valid sides: {', '.join(SIDES)}"
            )
        return self._camera.render(self.data, side)

    def close(self) -> None:
        self._camera.close()
