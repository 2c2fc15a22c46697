"""Robot backends behind one interface: ``make_robot(SimConfig() | UnitreeConfig())``.

Nothing heavy at import time: the MuJoCo and DDS backends load on first use.
"""

from services.robot.base import Robot, available_robots, make_robot, register_robot

__all__ = ["Robot", "available_robots", "make_robot", "register_robot"]
