"""The paper's tasks: each builds its world into a spec and judges success on physics."""

from world.tasks.base import (
    Placement,
    Region,
    Task,
    TaskInstance,
    available_tasks,
    is_gripper_geom,
    make_task,
    register_task,
    speed_m_s,
    touching,
)

__all__ = [
    "Placement",
    "Region",
    "Task",
    "TaskInstance",
    "available_tasks",
    "is_gripper_geom",
    "make_task",
    "register_task",
    "speed_m_s",
    "touching",
]
