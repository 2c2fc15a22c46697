"""What a task is: fixtures, free objects, seeded poses, a success predicate on physics.

A :class:`Task` builds its world into any ``MjSpec`` (:meth:`Task.build`): the robot's
physics scene (``services.robot.mujoco_sim``, ``SimConfig(task=...)``) and the
demonstrator's scene (:func:`world.scene.demo_scene`) both call it, so one seed gives one
instance in both. Its predicate (:meth:`Task.success`) reads only ``MjData``: object
poses, velocities and contacts.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from common.errors import ConfigError
from common.registry import Registry
from world.fixtures import Table, add_floor, add_lights, add_table
from world.objects import ObjectSpec, add_object

__all__ = [
    "Placement",
    "Region",
    "Task",
    "TaskInstance",
    "available_tasks",
    "make_task",
    "is_gripper_geom",
    "register_task",
    "speed_m_s",
    "touching",
]


@dataclass(frozen=True)
class Placement:
    """Where one object or fixture starts: centre position [m] and yaw [rad], world frame."""

    name: str
    pos_m: tuple[float, float, float]
    yaw_rad: float


@dataclass(frozen=True)
class TaskInstance:
    """One randomised instance of a task: equal seeds give equal instances."""

    task: str
    seed: int
    placements: tuple[Placement, ...]

    def placement(self, name: str) -> Placement:
        for p in self.placements:
            if p.name == name:
                return p
        raise ConfigError(
            f"task {self.task!r} places no {name!r}; placed: "
            f"{', '.join(p.name for p in self.placements)}"
        )


@dataclass(frozen=True)
class Region:
    """A rectangle on a table's top where objects are scattered (world x, y bounds) [m]."""

    table: str
    x_m: tuple[float, float]
    y_m: tuple[float, float]


_MAX_TRIES = 200
_GAP_M = 0.02  # free space kept between scattered objects [m]


class Task(ABC):
    """A task of the paper: subclasses set the class attributes and the predicate.

    Attributes:
        name: Registry name (set by :func:`register_task`).
        tables: The static tables.
        fixtures: Static objects placed on a table per seed (a plate, a basket, a bin).
        objects: Free objects (free joints), placed per seed.
        regions: Where each fixture and object is scattered, by name.
    """

    name: ClassVar[str]
    tables: ClassVar[tuple[Table, ...]]
    fixtures: ClassVar[tuple[ObjectSpec, ...]] = ()
    objects: ClassVar[tuple[ObjectSpec, ...]]
    regions: ClassVar[dict[str, Region]]

    def sample(self, seed: int) -> TaskInstance:
        """Scatter fixtures then objects in their regions, yaw uniform, none overlapping.

        Raises:
            ConfigError: a region is too small for what it must hold (after 200 draws).
        """
        rng = np.random.default_rng(seed)
        tables = {t.name: t for t in self.tables}
        placed: list[tuple[Placement, float]] = []
        for obj in (*self.fixtures, *self.objects):
            reg = self.regions[obj.name]
            top = tables[reg.table].top_z_m
            r = obj.footprint_radius_m
            for _ in range(_MAX_TRIES):
                x, y = rng.uniform(*reg.x_m), rng.uniform(*reg.y_m)
                if all(
                    np.hypot(x - p.pos_m[0], y - p.pos_m[1]) > r + pr + _GAP_M for p, pr in placed
                ):
                    break
            else:
                raise ConfigError(
                    f"task {self.name!r}: no free spot for {obj.name!r} in its region after "
                    f"{_MAX_TRIES} draws (seed {seed}); enlarge the region"
                )
            yaw = float(rng.uniform(-np.pi, np.pi))
            pos = (float(x), float(y), top + obj.half_height_m)  # resting on the top
            placed.append((Placement(obj.name, pos, yaw), r))
        return TaskInstance(self.name, seed, tuple(p for p, _ in placed))

    def build(self, spec: mujoco.MjSpec, instance: TaskInstance) -> None:
        """Add lights, floor, tables, fixtures and free objects of ``instance`` to ``spec``."""
        if instance.task != self.name:
            raise ConfigError(f"instance of task {instance.task!r} given to task {self.name!r}")
        add_lights(spec, over_m=tuple((t.pos_m[0], t.pos_m[1]) for t in self.tables))
        add_floor(spec)
        for t in self.tables:
            add_table(spec, t)
        for obj in self.fixtures:
            p = instance.placement(obj.name)
            add_object(spec.worldbody, obj, p.pos_m, p.yaw_rad, free=False)
        for obj in self.objects:
            p = instance.placement(obj.name)
            add_object(spec.worldbody, obj, p.pos_m, p.yaw_rad, free=True)

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is done in this physics state (``data`` after a step or forward)."""


def touching(model: mujoco.MjModel, data: mujoco.MjData, geom: str) -> set[str]:
    """Names of the geoms in contact with ``geom`` (unnamed ones as ``""``)."""
    g = model.geom(geom).id
    out = set()
    for c in data.contact[: data.ncon]:
        if g in (c.geom1, c.geom2):
            out.add(model.geom(c.geom2 if c.geom1 == g else c.geom1).name or "")
    return out


def is_gripper_geom(name: str) -> bool:
    """Whether a geom belongs to a gripper (:func:`world.gripper.add_gripper`'s names)."""
    return name.endswith(("_pad_a", "_pad_b", "_palm")) and name.startswith(("left_", "right_"))


def speed_m_s(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> float:
    """Linear speed of a free body's origin [m/s] (its free joint's world-frame velocity)."""
    j = model.body(body).jntadr[0]
    adr = model.jnt_dofadr[j]
    return float(np.linalg.norm(data.qvel[adr : adr + 3]))


def _load_builtin() -> None:
    import world.tasks.pick_place  # noqa: F401


_TASKS: Registry[Task] = Registry(("task", "tasks"), _load_builtin)
register_task = _TASKS.register


def make_task(name: str) -> Task:
    """The task registered as ``name``; ConfigError lists the valid names."""
    return _TASKS.make(name)


def available_tasks() -> tuple[str, ...]:
    return _TASKS.available()
