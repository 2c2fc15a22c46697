"""The MuJoCo scene the simulated wrist cameras look at, and its off-screen renderer.

A floor, a table with a plate and a few objects in front of the demonstrator's start,
a waste bin under the table, and two free-floating grippers (mocap bodies) whose pose is
set from the TCP keypoints. Each gripper carries a camera looking along its x axis
(the gripper's forward direction) and two fingers that open to the gripper width, so
the images show the fingers as a UMI fisheye view does.

Rendering needs an OpenGL context; on a headless machine set ``MUJOCO_GL=egl`` before
MuJoCo is imported (:func:`ensure_gl` does so when unset).
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["SCENE_XML", "WristScene", "ensure_gl"]

SCENE_XML = """
<mujoco model="bifrost_capture_scene">
  <visual>
    <global offwidth="640" offheight="640"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.55 0.58" rgb2="0.35 0.35 0.4"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.6 0.42 0.25" width="16" height="16"/>
    <material name="wood" texture="wood"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="6 6 0.1" material="floor"/>
    <body name="table" pos="0.75 0 0">
      <geom type="box" size="0.35 0.6 0.02" pos="0 0 0.73" material="wood"/>
      <geom type="box" size="0.02 0.02 0.36" pos=" 0.3  0.55 0.36" rgba="0.3 0.2 0.1 1"/>
      <geom type="box" size="0.02 0.02 0.36" pos=" 0.3 -0.55 0.36" rgba="0.3 0.2 0.1 1"/>
      <geom type="box" size="0.02 0.02 0.36" pos="-0.3  0.55 0.36" rgba="0.3 0.2 0.1 1"/>
      <geom type="box" size="0.02 0.02 0.36" pos="-0.3 -0.55 0.36" rgba="0.3 0.2 0.1 1"/>
      <geom name="plate" type="cylinder" size="0.1 0.008" pos="-0.1 0.2 0.758" rgba="0.95 0.95 0.95 1"/>
      <geom name="bread" type="box" size="0.06 0.04 0.03" pos="-0.12 -0.2 0.78" rgba="0.85 0.6 0.3 1"/>
      <geom name="cup" type="cylinder" size="0.035 0.05" pos="0.05 0.0 0.8" rgba="0.2 0.4 0.85 1"/>
      <geom name="ball" type="sphere" size="0.035" pos="0.1 -0.35 0.785" rgba="0.9 0.15 0.15 1"/>
      <geom name="eggplant" type="capsule" size="0.025 0.06" pos="0.0 0.4 0.78" euler="0 90 0"
            rgba="0.4 0.15 0.5 1"/>
      <geom name="bin" type="cylinder" size="0.12 0.15" pos="0.0 0.0 0.15" rgba="0.2 0.6 0.3 1"/>
    </body>
    <body name="left_gripper" mocap="true" pos="0 0.2 1.1">
      <geom type="box" size="0.04 0.035 0.025" pos="-0.08 0 0" rgba="0.15 0.15 0.15 1"/>
      <geom name="left_finger_a" type="box" size="0.035 0.006 0.012" pos="0 0.04 -0.03" rgba="0.9 0.8 0.1 1"/>
      <geom name="left_finger_b" type="box" size="0.035 0.006 0.012" pos="0 -0.04 -0.03" rgba="0.9 0.8 0.1 1"/>
      <camera name="left_wrist" pos="-0.05 0 0.03" xyaxes="0 -1 0 0.3 0 1" fovy="100"/>
    </body>
    <body name="right_gripper" mocap="true" pos="0 -0.2 1.1">
      <geom type="box" size="0.04 0.035 0.025" pos="-0.08 0 0" rgba="0.15 0.15 0.15 1"/>
      <geom name="right_finger_a" type="box" size="0.035 0.006 0.012" pos="0 0.04 -0.03" rgba="0.9 0.8 0.1 1"/>
      <geom name="right_finger_b" type="box" size="0.035 0.006 0.012" pos="0 -0.04 -0.03" rgba="0.9 0.8 0.1 1"/>
      <camera name="right_wrist" pos="-0.05 0 0.03" xyaxes="0 -1 0 0.3 0 1" fovy="100"/>
    </body>
  </worldbody>
</mujoco>
"""


def ensure_gl() -> None:
    """Select EGL (headless) rendering unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")


class WristScene:
    """The scene with both grippers; :meth:`render` draws one wrist camera as RGB.

    Args:
        size: Image width and height [px] (the policy's 224).
    """

    SIDES = ("left", "right")

    def __init__(self, size: int = 224):
        ensure_gl()
        import mujoco

        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(SCENE_XML)
        self.data = mujoco.MjData(self.model)
        self._mocap = {
            s: self.model.body_mocapid[self.model.body(f"{s}_gripper").id] for s in self.SIDES
        }
        self._fingers = {
            s: (self.model.geom(f"{s}_finger_a").id, self.model.geom(f"{s}_finger_b").id)
            for s in self.SIDES
        }
        self._renderer = mujoco.Renderer(self.model, height=size, width=size)
        self._opt = mujoco.MjvOption()
        mujoco.mj_forward(self.model, self.data)

    def set_gripper(
        self, side: str, pos_m: np.ndarray, quat_wxyz: np.ndarray, width_m: float
    ) -> None:
        mid = self._mocap[side]
        self.data.mocap_pos[mid] = pos_m
        self.data.mocap_quat[mid] = quat_wxyz
        a, b = self._fingers[side]
        half = 0.006 + max(0.0, float(width_m)) / 2
        self.model.geom_pos[a][1] = half
        self.model.geom_pos[b][1] = -half

    def render(self, side: str) -> np.ndarray:
        """RGB image (H×W×3 uint8) of the ``side`` wrist camera."""
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=f"{side}_wrist", scene_option=self._opt)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
