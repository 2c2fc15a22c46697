"""Simulated wrist cameras of the G1: ``python -m services.robot.cameras``.

Renders the left/right wrist views of the simulated robot from its published state and
publishes them where a real robot's cameras would (``robot/camera/{side}``). Nothing
heavy at import time; MuJoCo's headless EGL backend is selected before MuJoCo loads.
"""

from services.robot.cameras.scene import SIDES, SceneConfig, WristCameraScene, ensure_gl
from services.robot.cameras.service import CamerasConfig, run

ensure_gl()

__all__ = ["SIDES", "CamerasConfig", "SceneConfig", "WristCameraScene", "ensure_gl", "run"]
