"""The robot interface: one ABC, backends built from their config by a registry.

Modelled on lerobot's ``Robot`` (``connect``/``disconnect``/context manager): the
simulated G1 and the real one sit behind the same three calls, so the bridge process
and the controller never know which they drive.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Self

import numpy as np

from common.messages import JointCommand, RobotState
from common.registry import Registry

__all__ = ["Robot", "available_robots", "make_robot", "register_robot"]


# Imported on first use: `import services.robot` stays light (no MuJoCo, no DDS; unitree
# imports CycloneDDS only when it connects).
_ROBOTS: Registry[Robot] = Registry(
    ("robot backend", "backends"), ("services.robot.mujoco_sim", "services.robot.unitree")
)
#: Class decorator ``@register_robot(name, ConfigType)``: ``make_robot(config)`` builds it.
register_robot = _ROBOTS.register
available_robots = _ROBOTS.available
#: Build the backend of a config (SimConfig, UnitreeConfig); ConfigError lists the valid ones.
make_robot = _ROBOTS.make


class Robot(ABC):
    """A G1 that takes joint commands and reports its state.

    Backends keep applying the last command (PD at their own rate) until a new one
    arrives; ``read_state`` returns the newest proprioception without blocking.
    """

    name: ClassVar[str] = ""

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def connect(self) -> None:
        """Open the connection (or build the simulation); idempotent."""

    @abstractmethod
    def disconnect(self) -> None:
        """Close the connection; idempotent."""

    @abstractmethod
    def read_state(self) -> RobotState:
        """The newest robot state."""

    @abstractmethod
    def send_command(self, cmd: JointCommand) -> None:
        """Set the PD targets and gains the robot applies from now on."""

    @abstractmethod
    def command_grippers(self, width_m: np.ndarray) -> None:
        """Set the jaw openings (left, right) [m] the grippers servo to from now on.

        The measured openings come back in ``RobotState.gripper_width_m``.

        Raises:
            BifrostError: the robot has no grippers, or no driver for them (a typed
                subclass naming which); nothing is moved.
        """

    def info(self) -> dict[str, float]:
        """Backend figures for the bridge's heartbeat (e.g. the sim's real-time factor)."""
        return {}

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
