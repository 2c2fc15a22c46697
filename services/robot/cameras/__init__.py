"""Simulated wrist cameras of the G1: ``python -m services.robot.cameras``.

Renders the left/right wrist views of the simulated robot's world (the simulator's scene,
objects included) from its published state and publishes them where a real robot's
cameras would (``robot/camera/{side}``). MuJoCo's headless EGL backend is selected before
MuJoCo loads.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported (ensure_gl's rule)

from services.robot.cameras.scene import SIDES, SceneConfig, WristCameraScene, ensure_gl  # noqa: E402
from services.robot.cameras.service import CamerasConfig, run  # noqa: E402

__all__ = ["SIDES", "CamerasConfig", "SceneConfig", "WristCameraScene", "ensure_gl", "run"]
