"""``pick_place``: put the bread on the plate, among four distractors on one table.

The table stands 0.42 m ahead of the start (top 0.72 m high, 0.4 × 0.8 m; its front edge
0.22 m ahead), and the bread and the plate lie in its near half, within the reach of the
G1's right hand from where it starts (a top-down grasp at most 0.42 m ahead). The plate (a
static fixture) is scattered just left of the centre line, the bread on the right, the
distractors anywhere on the top.

Success: the bread rests on the plate, released: its centre is over the plate (horizontal
distance below the plate's radius), it touches the plate, no gripper touches it, and it
moves slower than 0.05 m/s.
"""

from __future__ import annotations

import mujoco
import numpy as np

from world.fixtures import Table
from world.objects import ObjectSpec
from world.tasks.base import Region, Task, register_task, released_at_rest, touching

__all__ = ["PickPlace"]

TABLE = Table("table", pos_m=(0.42, 0.0, 0.72), size_m=(0.4, 0.8))
PLATE = ObjectSpec("plate", "cylinder", (0.1, 0.008), (0.95, 0.95, 0.95, 1), mass_kg=0.3)
# 5 cm across its grasped (narrow) axis: the gripper opens 8 cm, leaving 1.5 cm a side.
# A dark crust: under the wrist cameras' headlight a tan loaf shows as pale as the wood.
BREAD = ObjectSpec("bread", "box", (0.05, 0.025, 0.03), (0.45, 0.22, 0.08, 1), mass_kg=0.1)
DISTRACTORS = (
    ObjectSpec("apple", "sphere", (0.035,), (0.8, 0.1, 0.1, 1), mass_kg=0.15),
    ObjectSpec("cup", "cylinder", (0.035, 0.05), (0.2, 0.4, 0.85, 1), mass_kg=0.1),
    ObjectSpec("banana", "capsule", (0.018, 0.05), (0.95, 0.85, 0.2, 1), mass_kg=0.12),
    ObjectSpec("juice", "box", (0.03, 0.025, 0.05), (0.9, 0.9, 0.85, 1), mass_kg=0.15),
)
_TOP = Region("table", (0.28, 0.56), (-0.32, 0.32))


@register_task("pick_place")
class PickPlace(Task):
    """Bread onto the plate; see the module docstring for the predicate."""

    tables = (TABLE,)
    fixtures = (PLATE,)
    objects = (BREAD, *DISTRACTORS)
    regions = {
        "plate": Region("table", (0.32, 0.42), (0.04, 0.14)),
        "bread": Region("table", (0.3, 0.42), (-0.28, -0.06)),
        **{d.name: _TOP for d in DISTRACTORS},
    }

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        bread = data.xpos[model.body("bread").id]
        plate = data.xpos[model.body("plate").id]
        return bool(
            np.hypot(*(bread[:2] - plate[:2])) < PLATE.size_m[0]
            and "plate" in touching(model, data, "bread")
            and released_at_rest(model, data, "bread")
        )
