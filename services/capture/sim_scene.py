"""The demonstrator's scene the simulated wrist cameras look at, and its renderer.

The shared room of :mod:`world` (floor, a table with its props in front of the
demonstrator's start, a bin under it) and two free-floating UMI grippers
(:func:`world.gripper.add_gripper`), posed from the TCP keypoints with their fingers at the
gripper widths. Each image comes from the gripper's own wrist camera through its fisheye
lens (:class:`world.fisheye.FisheyeLens`), the camera the robot carries on its wrists.

Rendering needs an OpenGL context; on a headless machine set ``MUJOCO_GL=egl`` before
MuJoCo is imported (:func:`ensure_gl` does so when unset).
"""

from __future__ import annotations

import numpy as np

from world.camera import ensure_gl

__all__ = ["TABLE", "WristScene", "ensure_gl"]

#: The demonstrator's table: 0.75 m ahead of its start, top 0.75 m high, 0.7 × 1.2 m.
TABLE = ((0.75, 0.0, 0.75), (0.7, 1.2))


class WristScene:
    """The scene with both grippers; :meth:`render` draws one wrist camera as RGB.

    Args:
        size: Image width and height [px] (the policy's 224).
    """

    SIDES = ("left", "right")

    def __init__(self, size: int = 224):
        ensure_gl()
        import mujoco

        from world import Table, add_room, configure_rendering
        from world.camera import WristCamera
        from world.fisheye import FisheyeLens
        from world.gripper import Gripper, add_gripper

        self._mj = mujoco
        spec = mujoco.MjSpec()
        configure_rendering(spec, size)
        add_room(spec, Table(pos_m=TABLE[0], size_m=TABLE[1]))
        for side, y in (("left", 0.2), ("right", -0.2)):
            add_gripper(spec.worldbody, spec, side, (0.0, y, 1.1), free=True)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._grippers = {s: Gripper(self.model, s) for s in self.SIDES}
        self._camera = WristCamera(self.model, FisheyeLens(size_px=size))
        mujoco.mj_forward(self.model, self.data)

    def set_gripper(
        self, side: str, pos_m: np.ndarray, quat_wxyz: np.ndarray, width_m: float
    ) -> None:
        """Pose one gripper: TCP position [m], orientation (w, x, y, z), jaw opening [m]."""
        g = self._grippers[side]
        g.place(self.data, pos_m, quat_wxyz)
        g.set_width(self.data, width_m)

    def render(self, side: str) -> np.ndarray:
        """RGB fisheye image (H×W×3 uint8) of the ``side`` wrist camera."""
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)
        return self._camera.render(self.data, side)

    def close(self) -> None:
        self._camera.close()
