"""Primitive objects that a gripper can hold, and how they enter a scene.

Every object is one primitive geom, every container five boxes: primitives render far
faster than meshes under software GL (``benchmarks/task_sim_speed.py`` measures it).
Free objects get a free joint; static ones (props, fixtures) are welded to their parent.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import ConfigError
from world.fixtures import WORLD_GROUP

__all__ = ["SHAPES", "Container", "ObjectSpec", "add_container", "add_object"]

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


@dataclass(frozen=True)
class Container:
    """An open box (a basket, a bin, a throwing target): a floor and four walls, static.

    Attributes:
        name: Body name; the geoms are ``{name}_floor`` and ``{name}_wall0..3``.
        inner_half_m: Half-extent of the inside (x, y) [m].
        height_m: Outside height, floor included [m].
        rgba: Colour.
        wall_m: Wall and floor thickness [m].
    """

    name: str
    inner_half_m: tuple[float, float]
    height_m: float
    rgba: tuple[float, float, float, float]
    wall_m: float = 0.01

    @property
    def half_height_m(self) -> float:
        return self.height_m / 2

    @property
    def footprint_radius_m(self) -> float:
        return float(np.hypot(*(np.asarray(self.inner_half_m) + self.wall_m)))

    def holds(self, data_pos_m: np.ndarray, origin_m: np.ndarray, yaw_rad: float) -> bool:
        """Whether a point (an object's centre, world) is inside, below the rim.

        Args:
            data_pos_m: The point [m].
            origin_m: The container's centre (its body position) [m].
            yaw_rad: The container's yaw [rad].
        """
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        d = np.asarray(data_pos_m, float) - np.asarray(origin_m, float)
        x, y = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        hx, hy = self.inner_half_m
        return bool(abs(x) < hx and abs(y) < hy and -self.half_height_m < d[2] < self.half_height_m)


def add_container(
    parent: mujoco.MjsBody,
    box: Container,
    pos_m: tuple[float, float, float] | np.ndarray,
    yaw_rad: float = 0.0,
) -> None:
    """Add the static open box ``box`` centred at ``pos_m`` in ``parent``, turned by yaw."""
    quat = [float(np.cos(yaw_rad / 2)), 0.0, 0.0, float(np.sin(yaw_rad / 2))]
    body = parent.add_body(name=box.name, pos=[float(v) for v in pos_m], quat=quat)
    hx, hy = box.inner_half_m
    w, hz = box.wall_m, box.half_height_m
    col = {"contype": WORLD_GROUP, "conaffinity": WORLD_GROUP, "rgba": list(box.rgba)}
    box_type = mujoco.mjtGeom.mjGEOM_BOX
    body.add_geom(
        name=f"{box.name}_floor",
        type=box_type,
        size=[hx + w, hy + w, w / 2],
        pos=[0, 0, -hz + w / 2],
        **col,
    )
    walls = (
        ((hx + w / 2, 0.0), (w / 2, hy + w)),
        ((-hx - w / 2, 0.0), (w / 2, hy + w)),
        ((0.0, hy + w / 2), (hx, w / 2)),
        ((0.0, -hy - w / 2), (hx, w / 2)),
    )
    for k, ((x, y), (sx, sy)) in enumerate(walls):
        body.add_geom(
            name=f"{box.name}_wall{k}", type=box_type, size=[sx, sy, hz], pos=[x, y, 0.0], **col
        )
