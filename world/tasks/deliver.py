"""``deliver``: pick the cup from table A, walk at least 2 m, put it on table B.

Table A stands 0.47 m ahead of the start (its front edge 0.27 m ahead: the G1's hips, at
the tables' height, clear it as the robot turns on the spot in front of it), table B 2.6 m
to its left, 0.42 m ahead (both 0.4 × 0.8 m, top 0.72 m), so the cup travels at least
2 m; the cup stands in table A's near right quarter, within the reach of the G1's right
hand from where it starts. Success: the cup stands upright on table B's top (its axis
within 18° of vertical), released, at rest.
"""

from __future__ import annotations

import mujoco

from world.fixtures import Table
from world.objects import ObjectSpec
from world.tasks.base import Region, Task, register_task, released_at_rest, touching

__all__ = ["Deliver"]

TABLE_A = Table("table_a", pos_m=(0.47, 0.0, 0.72), size_m=(0.4, 0.8))
TABLE_B = Table("table_b", pos_m=(0.42, 2.6, 0.72), size_m=(0.4, 0.8))
CUP = ObjectSpec("cup", "cylinder", (0.035, 0.05), (0.2, 0.4, 0.85, 1), mass_kg=0.1)
_UPRIGHT_COS = 0.95


@register_task("deliver")
class Deliver(Task):
    """The cup from table A to table B."""

    tables = (TABLE_A, TABLE_B)
    objects = (CUP,)
    regions = {"cup": Region("table_a", (0.32, 0.42), (-0.2, 0.02))}

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        axis_z = data.xmat[model.body("cup").id][8]  # the cup's z axis, world z component
        return bool(
            "table_b_top" in touching(model, data, "cup")
            and axis_z > _UPRIGHT_COS
            and released_at_rest(model, data, "cup")
        )
