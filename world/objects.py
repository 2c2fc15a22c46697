"""Primitive objects that a gripper can hold, and how they enter a scene.

Every object is one primitive geom (render cost: a scene of primitives draws a 224×224
frame in a few ms under software GL, a mesh robot in ~70 ms). Free objects get a free
joint; static ones (props, fixtures) are welded to their parent body.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import ConfigError
from world.fixtures import WORLD_GROUP

__all__ = ["SHAPES", "ObjectSpec", "add_object"]

SHAPES = ("box", "cylinder", "sphere", "capsule")
_GEOM = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
}
_NSIZE = {"box": 3, "cylinder": 2, "sphere": 1, "capsule": 2}
# A capsule lies along its body's x axis (an eggplant, a cucumber on a table).
_CAPSULE_QUAT = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]


@dataclass(frozen=True)
class ObjectSpec:
    """One primitive object.

    Attributes:
        name: Body and geom name (unique in a scene).
        shape: ``box``, ``cylinder``, ``sphere`` or ``capsule`` (a capsule lies along x).
        size_m: MuJoCo half-sizes [m]: box (x, y, z), cylinder (radius, half-height),
            sphere (radius,), capsule (radius, half-length of the straight part).
        rgba: Colour.
        mass_kg: Mass of a free object [kg].
        friction: Sliding friction coefficient (torsional 0.01, rolling 1e-4 with it).
    """

    name: str
    shape: str
    size_m: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    mass_kg: float = 0.1
    friction: float = 1.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ConfigError(
                f"object {self.name!r}: shape {self.shape!r} does not exist; "
                f"valid shapes: {', '.join(SHAPES)}"
            )
        if len(self.size_m) != _NSIZE[self.shape] or min(self.size_m) <= 0:
            raise ConfigError(
                f"object {self.name!r}: a {self.shape} needs {_NSIZE[self.shape]} positive "
                f"half-sizes, got {self.size_m}"
            )
        if self.mass_kg <= 0 or self.friction <= 0:
            raise ConfigError(f"object {self.name!r}: mass_kg and friction must be > 0")

    @property
    def half_height_m(self) -> float:
        """Height of the object's centre above the surface it rests on upright [m]."""
        if self.shape == "box":
            return self.size_m[2]
        if self.shape == "cylinder":
            return self.size_m[1]
        return self.size_m[0]  # sphere; capsule lying down

    @property
    def footprint_radius_m(self) -> float:
        """Radius of a circle that covers the object seen from above, any yaw [m]."""
        if self.shape == "box":
            return float(np.hypot(self.size_m[0], self.size_m[1]))
        if self.shape == "capsule":
            return self.size_m[0] + self.size_m[1]
        return self.size_m[0]


def add_object(
    parent: mujoco.MjsBody,
    obj: ObjectSpec,
    pos_m: tuple[float, float, float] | np.ndarray,
    yaw_rad: float = 0.0,
    free: bool = True,
) -> None:
    """Add ``obj`` to ``parent`` at ``pos_m`` (its centre, in the parent frame), turned by yaw.

    Args:
        parent: Body to attach to (the world body for free objects).
        obj: The object.
        pos_m: Centre of the object in the parent frame [m].
        yaw_rad: Rotation about the parent's z [rad].
        free: Give the object a free joint (``{name}_joint``); otherwise it is static.
    """
    quat = [float(np.cos(yaw_rad / 2)), 0.0, 0.0, float(np.sin(yaw_rad / 2))]
    body = parent.add_body(name=obj.name, pos=[float(v) for v in pos_m], quat=quat)
    if free:
        body.add_freejoint(name=f"{obj.name}_joint")
    body.add_geom(
        name=obj.name,
        type=_GEOM[obj.shape],
        size=[*obj.size_m, *([0.0] * (3 - len(obj.size_m)))],
        quat=_CAPSULE_QUAT if obj.shape == "capsule" else [1.0, 0.0, 0.0, 0.0],
        rgba=list(obj.rgba),
        mass=obj.mass_kg,
        condim=4,  # torsional friction: a held object does not spin between the pads
        friction=[obj.friction, 0.01, 0.0001],
        contype=WORLD_GROUP,
        conaffinity=WORLD_GROUP,
    )
