"""The UMI gripper on the G1's wrists, in place of the rubber hands.

:func:`mount_grippers` edits a G1 ``MjSpec`` (the mjlab model): on each
``{side}_wrist_yaw_link`` it deletes the rubber hand (its visual mesh geom and
``{side}_hand_collision``) and adds the gripper of :mod:`world.gripper` with its TCP (the
fingertip midpoint) exactly at the TCP keypoint frame of :class:`common.g1.KeypointFrames`
(the palm site plus the TCP offset, the site's orientation), so the point SKR and the
controller place is the point between the fingertips. The wrist yaw link keeps the MJCF's
inertia (it includes the rubber hand's mass); the gripper adds its own.
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.errors import ConfigError
from common.g1 import Keypoint, KeypointFrames
from common.geometry import mat_from_quat
from world.gripper import add_gripper

__all__ = ["SIDES", "mount_grippers"]

SIDES = ("left", "right")


def mount_grippers(spec: mujoco.MjSpec, frames: KeypointFrames | None = None) -> None:
    """Replace both rubber hands of a G1 spec by grippers, TCP at the TCP keypoint frame.

    Args:
        spec: A 29-DoF G1 (mjlab MJCF); edited in place.
        frames: Where the TCP keypoints sit (parent site and offset); the defaults of
            :class:`~common.g1.KeypointFrames` unless given.

    Raises:
        ConfigError: the spec has no wrist yaw link or TCP parent site for a side.
    """
    frames = frames or KeypointFrames()
    bodies = {b.name: b for b in spec.bodies}
    sites = {s.name: s for s in spec.sites}
    for side in SIDES:
        kp = Keypoint.LEFT_TCP if side == "left" else Keypoint.RIGHT_TCP
        link = bodies.get(f"{side}_wrist_yaw_link")
        site = sites.get(frames.parent[kp])
        if link is None or site is None or site.parent.name != link.name:
            raise ConfigError(
                f"the G1 spec needs a body {side}_wrist_yaw_link holding the site "
                f"{frames.parent[kp]!r} to mount the {side} gripper"
            )
        for geom in list(link.geoms):
            if geom.name == f"{side}_hand_collision" or "rubber_hand" in geom.meshname:
                spec.delete(geom)
        quat = np.asarray(site.quat, float)
        pos = np.asarray(site.pos, float) + mat_from_quat(quat) @ frames.offset(kp)
        add_gripper(link, spec, side, tuple(pos), tuple(quat))
