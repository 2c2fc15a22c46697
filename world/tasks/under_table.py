"""``under_table``: grasp a paper ball on the table, step back, crouch and drop it into the
bin under the table (the K7 task: the knees matter).

A deeper table (0.6 × 1.0 m, 0.6 m ahead, top 0.72 m) with the bin (0.22 × 0.22 m inside,
0.25 m high) on the floor under its middle; the paper ball on the near right of the top.
Success: the paper ball lies in the bin, released, at rest.
"""

from __future__ import annotations

from world.fixtures import Table
from world.objects import Container, ObjectSpec
from world.tasks.base import FLOOR, ContainerTask, Region, register_task

__all__ = ["UnderTable"]

TABLE = Table("table", pos_m=(0.6, 0.0, 0.72), size_m=(0.6, 1.0))
BIN = Container("bin", (0.11, 0.11), 0.25, (0.2, 0.6, 0.3, 1))
PAPER = ObjectSpec("paper_ball", "sphere", (0.03,), (0.95, 0.95, 0.95, 1), mass_kg=0.02)


@register_task("under_table")
class UnderTable(ContainerTask):
    """The paper ball from the table top into the bin under it."""

    num_keypoints = 7
    tables = (TABLE,)
    container = BIN
    objects = (PAPER,)
    regions = {
        "bin": Region(FLOOR, (0.57, 0.63), (-0.15, 0.15)),
        "paper_ball": Region("table", (0.38, 0.5), (-0.3, -0.1)),
    }
