"""The demonstrator's scene of a task: the task's world and two free-floating grippers."""

from __future__ import annotations

import mujoco

from world.fixtures import configure_grasping, configure_rendering
from world.gripper import add_gripper
from world.tasks import Task, TaskInstance

__all__ = ["GRIPPER_START_M", "demo_scene"]

#: Where the free grippers start before the demonstrator takes them (TCP, world) [m].
GRIPPER_START_M = {"left": (0.0, 0.25, 1.1), "right": (0.0, -0.25, 1.1)}


def demo_scene(task: Task, instance: TaskInstance, size_px: int = 224) -> mujoco.MjSpec:
    """The task's world (:meth:`Task.build`) with both free grippers, grasping contacts and
    cheap rendering, as a spec (compile it, or add to it first).

    Args:
        task: The task.
        instance: Its instance (:meth:`Task.sample`).
        size_px: Largest image side that will be rendered [px].
    """
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    configure_grasping(spec)
    configure_rendering(spec, size_px)
    task.build(spec, instance)
    for side, pos in GRIPPER_START_M.items():
        add_gripper(spec.worldbody, spec, side, pos, free=True)
    return spec
