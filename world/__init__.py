"""The task world: the scenes, objects, gripper and tasks shared by robot and demonstrator.

Both the robot's simulator (``services.robot``) and the demonstrator's capture scene
(``services.capture``) build their MuJoCo scenes from this package, so a demonstration
and its replay on the robot happen in one world. Everything builds on ``mujoco.MjSpec``
with primitive geoms only.
"""

from world.fixtures import (
    GRIPPER_GROUP,
    WORLD_GROUP,
    Table,
    add_floor,
    add_lights,
    add_table,
    configure_grasping,
    configure_rendering,
)
from world.objects import ObjectSpec, add_object
from world.room import TABLE_PROPS, add_room

__all__ = [
    "GRIPPER_GROUP",
    "TABLE_PROPS",
    "WORLD_GROUP",
    "ObjectSpec",
    "Table",
    "add_floor",
    "add_lights",
    "add_object",
    "add_room",
    "add_table",
    "configure_grasping",
    "configure_rendering",
]
