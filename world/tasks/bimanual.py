"""``bimanual``: the right hand puts the eggplant into the basket, then the left hand the
cucumber.

The basket (a static open box) stands in the middle of a table 0.5 m ahead, the eggplant
to its right, the cucumber to its left. Success (final state): both vegetables lie in the
basket, released and at rest. The order and the hands are the demonstration's script;
the predicate judges the state only.
"""

from __future__ import annotations

from world.fixtures import Table
from world.objects import Container, ObjectSpec
from world.tasks.base import ContainerTask, Region, register_task

__all__ = ["Bimanual"]

TABLE = Table("table", pos_m=(0.5, 0.0, 0.72), size_m=(0.4, 1.0))
BASKET = Container("basket", (0.1, 0.12), 0.08, (0.55, 0.4, 0.2, 1))
EGGPLANT = ObjectSpec("eggplant", "capsule", (0.025, 0.05), (0.4, 0.15, 0.5, 1), mass_kg=0.15)
CUCUMBER = ObjectSpec("cucumber", "capsule", (0.02, 0.06), (0.2, 0.55, 0.2, 1), mass_kg=0.12)


@register_task("bimanual")
class Bimanual(ContainerTask):
    """Eggplant (right) then cucumber (left) into the basket."""

    tables = (TABLE,)
    container = BASKET
    objects = (EGGPLANT, CUCUMBER)
    regions = {
        "basket": Region("table", (0.48, 0.52), (-0.02, 0.02)),
        "eggplant": Region("table", (0.4, 0.6), (-0.36, -0.28)),
        "cucumber": Region("table", (0.4, 0.6), (0.28, 0.36)),
    }
