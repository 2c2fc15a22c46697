"""The world the simulated wrist cameras see: the robot simulator's own scene.

The scene is the simulator's model, built from the same
:class:`~world.g1_sim.SimConfig` as the robot bridge's (task, seed and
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
from world.g1_sim import SimConfig, SimScene
from world.mount import SIDES

__all__ = ["SceneConfig", "WristCameraScene", "ensure_gl"]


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
        jpeg_quality: JPEG quality of the published images (0-100).
        robot_visual: Also draw the G1's visual meshes (several times the cost of a frame).
    """

    sim: SimConfig = field(default_factory=SimConfig)
    size_px: int = 224
    jpeg_quality: int = 90
    robot_visual: bool = False

    def __post_init__(self) -> None:
        if not 16 <= self.size_px <= 2048:
            raise ConfigError(f"size_px must be in [16, 2048], got {self.size_px}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in [0, 100], got {self.jpeg_quality}")
        if not self.sim.grippers:
            raise ConfigError("the wrist cameras are the grippers': set sim.grippers")


class WristCameraScene(SimScene):
    """The simulator's scene; :meth:`set_state` poses it, :meth:`render` draws one camera.

    Args:
        cfg: Scene settings.
    """

    def __init__(self, cfg: SceneConfig = SceneConfig()):
        ensure_gl()
        from world.camera import WristCamera
        from world.fisheye import FisheyeLens

        super().__init__(cfg.sim)
        self.cfg = cfg
        self._camera = WristCamera(
            self.model, FisheyeLens(size_px=cfg.size_px), robot_visual=cfg.robot_visual
        )

    def set_state(self, state: RobotState) -> None:
        """Pose the scene (:meth:`SimScene.set_state`) and its camera-attached lights."""
        super().set_state(state)
        self._mj.mj_camlight(self.model, self.data)

    def render(self, side: str) -> np.ndarray:
        """RGB fisheye image (size, size, 3) uint8 of the ``side`` wrist camera."""
        if side not in SIDES:
            raise ConfigError(
                f"camera side {side!r} does not exist; valid sides: {', '.join(SIDES)}"
            )
        return self._camera.render(self.data, side)

    def close(self) -> None:
        self._camera.close()
