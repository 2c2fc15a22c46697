"""Robot backends behind one interface: ``make_robot(SimConfig() | UnitreeConfig())``.

Nothing heavy at import time: the MuJoCo and DDS backends load on first use.
"""

from typing import TYPE_CHECKING

from services.robot.base import Robot, available_robots, make_robot, register_robot

if TYPE_CHECKING:  # the names type checkers see; at run time __getattr__ loads them
    from services.robot.mujoco_sim import MujocoSimRobot, SimConfig

__all__ = [
    "MujocoSimRobot",
    "Robot",
    "SimConfig",
    "available_robots",
    "make_robot",
    "register_robot",
]


def __getattr__(name: str):
    if name in ("MujocoSimRobot", "SimConfig"):
        from services.robot import mujoco_sim

        return getattr(mujoco_sim, name)
    raise AttributeError(name)
