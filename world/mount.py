"""The UMI gripper on the G1's wrists, in place of the rubber hands.

:func:`mount_grippers` edits a G1 ``MjSpec`` (the mjlab model): on each
``{side}_wrist_yaw_link`` it deletes the rubber hand (its visual mesh geom and
``{side}_hand_collision``) and adds the gripper of :mod:`world.gripper` with its TCP (the
fingertip midpoint) exactly at the TCP keypoint frame of :class:`common.g1.KeypointFrames`
(the palm site plus the TCP offset, the site's orientation), so the point SKR and the
controller place is the point between the fingertips.

The gripper replaces the hand's mass too: the MJCF's wrist yaw link inertial (0.2546 kg,
centre of mass at x = 0.0708 m) is the link and its rubber hand together. That centre lies
59 % of the way from the link mesh's centroid (x = 0.0206 m) to the hand mesh's
(x = 0.1061 m), so the hand weighs 0.59 · 0.2546 ≈ :data:`RUBBER_HAND_MASS_KG`; the link
keeps the rest, at its mesh's centroid with its mesh's inertia (uniform density).
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.errors import ConfigError
from common.g1 import Keypoint, KeypointFrames
from common.geometry import mat_from_quat
from world.gripper import add_gripper

__all__ = ["RUBBER_HAND_MASS_KG", "SIDES", "mount_grippers"]

SIDES = ("left", "right")
RUBBER_HAND_MASS_KG = 0.15  #: the G1's rubber hand (module docstring) [kg]
_BARE_LINK_COM_M = (0.0206, 0.0009, 0.0)  # left link; the right one mirrors y [m]
_BARE_LINK_INERTIA_PER_KG = (4.31e-4, 5.24e-4, 3.19e-4)  # principal, along the link's axes [m²]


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
        _remove_hand_mass(link, side)
        quat = np.asarray(site.quat, float)
        pos = np.asarray(site.pos, float) + mat_from_quat(quat) @ frames.offset(kp)
        add_gripper(link, spec, side, tuple(pos), tuple(quat))


def _remove_hand_mass(link: mujoco.MjsBody, side: str) -> None:
    """The wrist yaw link without its rubber hand: the bare link's mass, centre of mass, inertia."""
    mass = float(link.mass) - RUBBER_HAND_MASS_KG
    if mass <= 0:
        raise ConfigError(
            f"{side}_wrist_yaw_link weighs {link.mass} kg, not more than its rubber hand "
            f"({RUBBER_HAND_MASS_KG} kg): not the mjlab G1's wrist"
        )
    x, y, z = _BARE_LINK_COM_M
    link.mass = mass
    link.ipos = [x, y if side == "left" else -y, z]
    link.iquat = [1.0, 0.0, 0.0, 0.0]
    link.inertia = [mass * i for i in _BARE_LINK_INERTIA_PER_KG]
