"""The room every scene shares: lights, floor, an optional table with static props.

:func:`add_room` is what the robot's physics scene, the robot's wrist-camera scene and the
demonstrator's scene all call, so that they show one world. The props are static
(welded to the table or the floor); a task (:mod:`world.tasks`) brings free objects.
"""

from __future__ import annotations

import mujoco

from world.fixtures import Table, add_floor, add_lights, add_table
from world.objects import ObjectSpec, add_object

__all__ = ["TABLE_PROPS", "add_room"]

#: Static props on the table: (object, centre relative to the top's centre, x y [m], yaw [rad]).
TABLE_PROPS: tuple[tuple[ObjectSpec, tuple[float, float], float], ...] = (
    (ObjectSpec("prop_plate", "cylinder", (0.1, 0.008), (0.95, 0.95, 0.95, 1)), (-0.1, 0.2), 0.0),
    (ObjectSpec("prop_bread", "box", (0.06, 0.04, 0.03), (0.85, 0.6, 0.3, 1)), (-0.12, -0.2), 0.0),
    (ObjectSpec("prop_cup", "cylinder", (0.035, 0.05), (0.2, 0.4, 0.85, 1)), (0.05, 0.0), 0.0),
    (ObjectSpec("prop_ball", "sphere", (0.035,), (0.9, 0.15, 0.15, 1)), (0.1, -0.35), 0.0),
    (ObjectSpec("prop_eggplant", "capsule", (0.025, 0.06), (0.4, 0.15, 0.5, 1)), (0.0, 0.4), 1.57),
)
#: A waste bin on the floor under the table (radius, half-height [m]).
_BIN = ObjectSpec("prop_bin", "cylinder", (0.12, 0.15), (0.2, 0.6, 0.3, 1))


def add_room(spec: mujoco.MjSpec, table: Table | None = None, props: bool = True) -> None:
    """Lights, the floor and, with ``table``, the table and (``props``) its static props."""
    add_lights(spec, over_m=((table.pos_m[0], table.pos_m[1]),) if table else ())
    add_floor(spec)
    if table is None:
        return
    body = add_table(spec, table)
    if not props:
        return
    for obj, (dx, dy), yaw in TABLE_PROPS:
        add_object(body, obj, (dx, dy, table.top_z_m + obj.half_height_m), yaw, free=False)
    add_object(body, _BIN, (0.0, 0.0, _BIN.half_height_m), free=False)
