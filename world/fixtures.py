"""The static parts of every scene: floor, lights, tables, render settings, contact groups.

Both the robot's scenes (physics and wrist-camera render) and the demonstrator's scene
are built from these functions on a ``mujoco.MjSpec``, so the worlds agree by construction.
World frame: z up, x forward from the start pose, origin on the floor under the start pelvis.

Contact groups (MuJoCo's bit test: two geoms touch when ``contype_a & conaffinity_b`` or
``contype_b & conaffinity_a`` is non-zero):

- the robot's own collision geoms keep the MJCF's ``contype = conaffinity = 1``;
- gripper geoms use 2 (:data:`GRIPPER_GROUP`), so a gripper never collides with the arm it
  is mounted on;
- floor, tables and task objects use 3 (:data:`WORLD_GROUP`): they touch both.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

__all__ = [
    "GRIPPER_GROUP",
    "WORLD_GROUP",
    "Table",
    "add_floor",
    "add_lights",
    "add_table",
    "configure_grasping",
    "configure_rendering",
]

GRIPPER_GROUP = 2
WORLD_GROUP = 3

_TOP_THICKNESS_M = 0.04
_LEG_HALF_M = 0.025
_WOOD = (0.6, 0.4, 0.25, 1.0)
_LEG = (0.4, 0.3, 0.2, 1.0)


@dataclass(frozen=True)
class Table:
    """A four-legged table.

    Attributes:
        name: Body name; its geoms are ``{name}_top`` and ``{name}_leg0..3``.
        pos_m: Centre of the top surface in the world (x, y, z) [m].
        size_m: Full extent of the top (x, y) [m].
    """

    name: str = "table"
    pos_m: tuple[float, float, float] = (3.0, 0.0, 0.75)
    size_m: tuple[float, float] = (0.6, 1.0)

    @property
    def top_z_m(self) -> float:
        """Height of the top surface [m]."""
        return self.pos_m[2]


def configure_rendering(spec: mujoco.MjSpec, size_px: int) -> None:
    """Cheap off-screen rendering: no shadows, no multisampling, a bright headlight.

    Args:
        spec: The scene to configure.
        size_px: Largest image side that will be rendered [px] (sets the off-screen buffer).
    """
    spec.visual.global_.offwidth = max(size_px, 640)
    spec.visual.global_.offheight = max(size_px, 640)
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0  # software GL renders about twice as fast without
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]


def configure_grasping(spec: mujoco.MjSpec) -> None:
    """Contact settings under which a squeezed object does not creep out of the fingers.

    Elliptic friction cones with ``impratio`` 10 (MuJoCo's advice for grasping): with the
    default pyramidal cones and ``impratio`` 1 the soft friction lets a squeezed object
    creep out of the fingers over seconds. (No-slip iterations would hold still better
    but double the G1's physics step.)
    """
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0


def add_lights(spec: mujoco.MjSpec, over_m: tuple[tuple[float, float], ...] = ()) -> None:
    """A light 3 m above the origin and one 2 m above each (x, y) in ``over_m``; no shadows."""
    world = spec.worldbody
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], castshadow=False)
    for x, y in over_m:
        world.add_light(pos=[x, y, 2.75], dir=[0, 0, -1], castshadow=False)


def add_floor(spec: mujoco.MjSpec) -> None:
    """A checkered ground plane ``floor`` (sliding friction 1.0, condim 3).

    Its rendering grid (the plane's third size) is 0.5 m: MuJoCo draws a plane as quads of
    that spacing, and 0.05 m quads made the floor most of a wrist frame's cost under
    software GL; the checker texture is drawn per pixel either way.
    """
    grid = spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        width=256,
        height=256,
        rgb1=[0.55, 0.55, 0.58],
        rgb2=[0.35, 0.35, 0.4],
    )
    floor = spec.add_material(name="floor", texrepeat=[8, 8])
    floor.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = grid.name
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[10, 10, 0.5],
        material="floor",
        condim=3,
        friction=[1.0, 0.005, 0.0001],
        contype=WORLD_GROUP,
        conaffinity=WORLD_GROUP,
    )


def add_table(spec: mujoco.MjSpec, table: Table) -> mujoco.MjsBody:
    """A static table: a 4 cm top whose upper surface is at ``table.pos_m`` and four legs.

    Returns:
        The table's body (origin on the floor under the top's centre).
    """
    x, y, top = table.pos_m
    sx, sy = table.size_m
    body = spec.worldbody.add_body(name=table.name, pos=[x, y, 0])
    body.add_geom(
        name=f"{table.name}_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[sx / 2, sy / 2, _TOP_THICKNESS_M / 2],
        pos=[0, 0, top - _TOP_THICKNESS_M / 2],
        rgba=list(_WOOD),
        contype=WORLD_GROUP,
        conaffinity=WORLD_GROUP,
    )
    leg_h = top - _TOP_THICKNESS_M
    for k, (dx, dy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        body.add_geom(
            name=f"{table.name}_leg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[_LEG_HALF_M, _LEG_HALF_M, leg_h / 2],
            pos=[dx * (sx / 2 - 0.04), dy * (sy / 2 - 0.04), leg_h / 2],
            rgba=list(_LEG),
            contype=WORLD_GROUP,
            conaffinity=WORLD_GROUP,
        )
    return body
