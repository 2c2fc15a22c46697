"""What a task is: fixtures, free objects, seeded poses, a success predicate on physics.

A :class:`Task` builds its world into any ``MjSpec`` (:meth:`Task.build`): the robot's
physics scene (``services.robot.mujoco_sim``, ``SimConfig(task=...)``) and the
demonstrator's scene (:func:`world.scene.demo_scene`) both call it, so one seed gives one
instance in both. Its predicate (:meth:`Task.success`) reads only ``MjData``: object
poses, velocities and contacts.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import mujoco
import numpy as np

from common.errors import ConfigError
from world.fixtures import Table, add_floor, add_lights, add_table
from world.objects import Container, ObjectSpec, add_container, add_object

__all__ = [
    "FLOOR",
    "MAX_REST_SPEED_M_S",
    "ContainerTask",
    "Placement",
    "Region",
    "Task",
    "TaskInstance",
    "at_rest_in",
    "available_tasks",
    "make_task",
    "is_gripper_geom",
    "register_task",
    "released_at_rest",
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


#: The region name of the floor (a table's name otherwise).
FLOOR = "floor"


@dataclass(frozen=True)
class Region:
    """A rectangle on a table's top (or on the floor, ``FLOOR``) where objects are
    scattered (world x, y bounds) [m]."""

    table: str
    x_m: tuple[float, float]
    y_m: tuple[float, float]


#: An object slower than this is at rest [m/s].
MAX_REST_SPEED_M_S = 0.05
_MAX_TRIES = 200
_GAP_M = 0.02  # free space kept between scattered objects [m]


class Task(ABC):
    """A task of the paper: subclasses set the class attributes and the predicate.

    Attributes:
        name: Registry name (set by :func:`register_task`).
        tables: The static tables.
        fixtures: Static objects and containers placed per seed (a plate, a basket, a bin).
        objects: Free objects (free joints), placed per seed.
        regions: Where each fixture and object is scattered, by name.
        num_keypoints: The layout the task is demonstrated in: 5 (K5), or 7 (K7) where the
            knees matter.
    """

    name: ClassVar[str]
    tables: ClassVar[tuple[Table, ...]]
    fixtures: ClassVar[tuple[ObjectSpec | Container, ...]] = ()
    objects: ClassVar[tuple[ObjectSpec, ...]]
    regions: ClassVar[dict[str, Region]]
    num_keypoints: ClassVar[int] = 5

    def sample(self, seed: int) -> TaskInstance:
        """Scatter fixtures then objects in their regions, yaw uniform; on one surface
        (a table top, the floor) their footprint circles stay 2 cm apart. An object with
        no free spot after 200 draws restarts the whole scatter (same generator), up to
        200 times.

        Raises:
            ConfigError: a region is too small for what it must hold.
        """
        rng = np.random.default_rng(seed)
        tops = {t.name: t.top_z_m for t in self.tables} | {FLOOR: 0.0}
        stuck = ""
        for _ in range(_MAX_TRIES):
            placed, stuck = self._scatter(rng, tops)
            if not stuck:
                return TaskInstance(self.name, seed, placed)
        raise ConfigError(
            f"task {self.name!r}: no free spot for {stuck!r} in its region after "
            f"{_MAX_TRIES} scatters of {_MAX_TRIES} draws (seed {seed}); enlarge the region"
        )

    def _scatter(
        self, rng: np.random.Generator, tops: dict[str, float]
    ) -> tuple[tuple[Placement, ...], str]:
        """One scatter: the placements, and the name of the object that found no spot
        ("" when all did)."""
        placed: list[tuple[Placement, float, str]] = []
        for obj in (*self.fixtures, *self.objects):
            reg = self.regions[obj.name]
            top = tops[reg.table]
            r = obj.footprint_radius_m
            others = [(p.pos_m, pr) for p, pr, surface in placed if surface == reg.table]
            for _ in range(_MAX_TRIES):
                x, y = rng.uniform(*reg.x_m), rng.uniform(*reg.y_m)
                if all(np.hypot(x - p[0], y - p[1]) > r + pr + _GAP_M for p, pr in others):
                    break
            else:
                return (), obj.name
            yaw = float(rng.uniform(-np.pi, np.pi))
            pos = (float(x), float(y), top + obj.half_height_m)  # resting on the top
            placed.append((Placement(obj.name, pos, yaw), r, reg.table))
        return tuple(p for p, _, _ in placed), ""

    def build(self, spec: mujoco.MjSpec, instance: TaskInstance) -> None:
        """Add lights, floor, tables, fixtures and free objects of ``instance`` to ``spec``."""
        if instance.task != self.name:
            raise ConfigError(f"instance of task {instance.task!r} given to task {self.name!r}")
        add_lights(spec, over_m=tuple((t.pos_m[0], t.pos_m[1]) for t in self.tables))
        add_floor(spec)
        for t in self.tables:
            add_table(spec, t)
        for fix in self.fixtures:
            p = instance.placement(fix.name)
            if isinstance(fix, Container):
                add_container(spec.worldbody, fix, p.pos_m, p.yaw_rad)
            else:
                add_object(spec.worldbody, fix, p.pos_m, p.yaw_rad, free=False)
        for obj in self.objects:
            p = instance.placement(obj.name)
            add_object(spec.worldbody, obj, p.pos_m, p.yaw_rad, free=True)

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is done in this physics state (``data`` after a step or forward)."""


class ContainerTask(Task):
    """A task done when every free object lies in :attr:`container`, released, at rest
    (:func:`at_rest_in`, all objects at once: the final state, whatever the order).

    Subclasses set ``container`` instead of ``fixtures``: it is the task's one fixture,
    scattered in ``regions[container.name]``.
    """

    container: ClassVar[Container]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.fixtures = (cls.container,)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return all(at_rest_in(model, data, o.name, self.container) for o in self.objects)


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


def released_at_rest(model: mujoco.MjModel, data: mujoco.MjData, obj: str) -> bool:
    """Whether the free body ``obj`` (and its geom of that name) touches no gripper geom and
    moves slower than ``MAX_REST_SPEED_M_S`` (0.05 m/s)."""
    return (
        not any(is_gripper_geom(n) for n in touching(model, data, obj))
        and speed_m_s(model, data, obj) < MAX_REST_SPEED_M_S
    )


def at_rest_in(model: mujoco.MjModel, data: mujoco.MjData, obj: str, box: Container) -> bool:
    """Whether ``obj`` lies in the container ``box`` (a fixture in the model),
    :func:`released_at_rest`."""
    yaw = _yaw(data.xquat[model.body(box.name).id])
    return box.holds(
        data.xpos[model.body(obj).id], data.xpos[model.body(box.name).id], yaw
    ) and released_at_rest(model, data, obj)


def _yaw(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _load_builtin() -> None:
    import world.tasks.bimanual  # noqa: F401
    import world.tasks.deliver  # noqa: F401
    import world.tasks.pick_place  # noqa: F401
    import world.tasks.throw  # noqa: F401
    import world.tasks.under_table  # noqa: F401


T = TypeVar("T", bound="Task")
_TASKS: dict[str, type[Task]] = {}  # name → task class; tasks are chosen by name (``--task``)


def register_task(name: str) -> Callable[[type[T]], type[T]]:
    """Class decorator: ``make_task(name)`` builds this task; sets ``cls.name``."""

    def deco(cls: type[T]) -> type[T]:
        _TASKS[name] = cls
        cls.name = name
        return cls

    return deco


def make_task(name: str) -> Task:
    """The task registered as ``name``; ConfigError lists the valid names."""
    _load_builtin()
    try:
        return _TASKS[name]()
    except KeyError:
        raise ConfigError(
            f"unknown task {name!r}; available tasks: {', '.join(available_tasks())}"
        ) from None


def available_tasks() -> tuple[str, ...]:
    """The registered tasks' names, sorted."""
    _load_builtin()
    return tuple(sorted(_TASKS))
