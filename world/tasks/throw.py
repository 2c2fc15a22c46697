"""``throw``: wind up and release a ball so that it lands in a target at least 1.5 m away.

The ball lies on the right half of a table 0.5 m ahead; the target (an open box on the
floor, 0.4 × 0.4 m inside) stands 2.1 to 2.5 m ahead, so at least 1.5 m from the ball.
Success: the ball lies in the target, released, at rest (a ball that misses rolls away;
one never released is still touching a gripper).
"""

from __future__ import annotations

from world.fixtures import Table
from world.objects import Container, ObjectSpec
from world.tasks.base import FLOOR, ContainerTask, Region, register_task

__all__ = ["Throw"]

TARGET = Container("target", (0.2, 0.2), 0.15, (0.85, 0.3, 0.2, 1))
BALL = ObjectSpec("ball", "sphere", (0.035,), (0.95, 0.95, 0.2, 1), mass_kg=0.1)


@register_task("throw")
class Throw(ContainerTask):
    """The ball into the target on the floor."""

    tables = (Table("table", pos_m=(0.5, 0.0, 0.72), size_m=(0.4, 0.8)),)
    container = TARGET
    objects = (BALL,)
    regions = {
        "target": Region(FLOOR, (2.1, 2.5), (-0.5, 0.5)),
        "ball": Region("table", (0.4, 0.6), (-0.3, -0.1)),
    }
