"""Wrist cameras of the G1: ``python -m services.robot.cameras [camera:sim|camera:opencv]``.

``camera:sim`` renders the left/right wrist views of the simulated robot's world (the
simulator's scene, objects included) from its published state; ``camera:opencv`` reads
the real robot's wrist cameras. Both publish on ``robot/camera/{side}``
(:mod:`services.robot.cameras.service`). MuJoCo's headless EGL backend is selected before
MuJoCo loads.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported (ensure_gl's rule)

from services.robot.cameras.scene import SceneConfig, WristCameraScene, ensure_gl  # noqa: E402
from services.robot.cameras.service import CameraBackendConfig, CamerasConfig, run  # noqa: E402

__all__ = [
    "CameraBackendConfig",
    "CamerasConfig",
    "SceneConfig",
    "WristCameraScene",
    "ensure_gl",
    "run",
]
