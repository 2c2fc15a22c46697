"""Rendering a gripper's wrist camera through its fisheye lens.

Needs an OpenGL context: on a headless machine set ``MUJOCO_GL=egl`` before MuJoCo is
first imported (:func:`ensure_gl`, called by the services' packages at import).
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from common.errors import ConfigError
from world.fisheye import FisheyeLens

__all__ = ["NEAR_M", "ROBOT_VISUAL_GROUP", "WristCamera", "ensure_gl"]


def ensure_gl() -> None:
    """Select EGL (headless) rendering unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")


#: The wrist cameras' near clipping plane, from the lens [m]: MuJoCo's is ``vis.map.znear``
#: times the model's extent, which differs from world to world (the demonstrator's
#: pick_place world 3.2 m, the G1's 2.4 m, where the palm's edge then shows as a dark arc).
NEAR_M = 0.032

#: Geom group of the G1's visual meshes in the mjlab MJCF (its collision geoms are in 3,
#: which MuJoCo does not draw by default; grippers, floor, tables and objects are in 0).
ROBOT_VISUAL_GROUP = 2


class WristCamera:
    """Fisheye images of the ``{side}_wrist`` cameras of a compiled model.

    Views are cheap: no shadows, no multisampling (the model's off-screen quality is set so
    before the renderer's context is made; visual fields only, physics is untouched), and
    by default without the G1's visual meshes: what a wrist camera sees of the robot is
    its own gripper, and the meshes' 393k faces cost several times the rest of a frame.
    The near plane is :data:`NEAR_M` from the lens in every world (set on the model).

    Args:
        model: A model with gripper cameras (:func:`world.gripper.add_gripper`).
        lens: The lens model; its ``render_fovy_deg`` must be the cameras' ``fovy``.
        robot_visual: Draw the G1's visual meshes (geom group :data:`ROBOT_VISUAL_GROUP`).
    """

    def __init__(
        self, model: mujoco.MjModel, lens: FisheyeLens | None = None, robot_visual: bool = False
    ):
        self.lens = lens or FisheyeLens()
        self.model = model
        cams = [model.camera(i).name for i in range(model.ncam)]
        for name in cams:
            fovy = float(model.cam_fovy[model.camera(name).id])
            if name.endswith("_wrist") and abs(fovy - self.lens.render_fovy_deg) > 1e-6:
                raise ConfigError(
                    f"camera {name!r} has fovy {fovy} but the lens expects "
                    f"{self.lens.render_fovy_deg}"
                )
        self._cameras = tuple(cams)
        px = self.lens.render_px
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        model.vis.map.znear = NEAR_M / model.stat.extent
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, px)
        model.vis.global_.offheight = max(model.vis.global_.offheight, px)
        self._renderer = mujoco.Renderer(model, height=px, width=px)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[ROBOT_VISUAL_GROUP] = robot_visual

    def render(self, data: mujoco.MjData, side: str) -> np.ndarray:
        """RGB fisheye image (size, size, 3) uint8 of the ``side`` wrist camera.

        The caller runs kinematics (``mj_forward`` or ``mj_kinematics`` + ``mj_camlight``)
        after posing ``data``.
        """
        name = f"{side}_wrist"
        if name not in self._cameras:
            raise ConfigError(
                f"camera {name!r} does not exist; available cameras: {', '.join(self._cameras)}"
            )
        self._renderer.update_scene(data, camera=name, scene_option=self._opt)
        return self.lens.remap(self._renderer.render())

    def close(self) -> None:
        self._renderer.close()
