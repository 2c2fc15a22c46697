"""The robot interface: one ABC, backends chosen from a registry by name.

Modelled on lerobot's ``Robot`` (``connect``/``disconnect``/context manager): the
simulated G1 and the real one sit behind the same three calls, so the bridge process
and the controller never know which they drive.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar, TypeVar

from common.errors import ConfigError
from common.messages import JointCommand, RobotState

__all__ = ["Robot", "available_robots", "make_robot", "register_robot"]

_REGISTRY: dict[str, Callable[..., Robot]] = {}
R = TypeVar("R", bound=type)


def register_robot(name: str) -> Callable[[R], R]:
    """Class decorator: make a backend constructible as ``make_robot(name, ...)``."""

    def deco(cls: R) -> R:
        _REGISTRY[name] = cls
        cls.name = name  # type: ignore[attr-defined]
        return cls

    return deco


def available_robots() -> tuple[str, ...]:
    _load_builtin_backends()
    return tuple(sorted(_REGISTRY))


def make_robot(name: str, **kwargs: Any) -> Robot:
    """Build the backend registered as ``name`` (``"mujoco"``, ``"unitree"``).

    Raises:
        ConfigError: no such backend; the message lists the registered ones.
    """
    _load_builtin_backends()
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"robot backend {name!r} does not exist; available backends: "
                          f"{', '.join(sorted(_REGISTRY))}") from None
    return factory(**kwargs)


def _load_builtin_backends() -> None:
    # Imported lazily so that `import services.robot` stays light (no MuJoCo, no DDS).
    from services.robot import mujoco_sim  # noqa: F401
    try:
        from services.robot import unitree  # noqa: F401
    except ImportError:  # the DDS extra is optional
        pass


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

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
