"""The capture source interface: one ABC, backends built from their config by a registry.

A source turns some device (a PICO headset, a gripper encoder, a wrist camera, or a
scripted demonstrator) into bus messages. The capture service calls :meth:`Source.poll`
from its own loop at the keypoint rate; sources that produce slower streams on their own
threads (cameras, rendering) hand back whatever arrived since the last poll.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, Self, TypeVar

from common.errors import BifrostError, DeviceError
from common.messages import Message
from common.registry import Registry
from common.topics import Topic

__all__ = [
    "Emission",
    "NoDeviceError",
    "Source",
    "StaleSampleError",
    "available_sources",
    "make_source",
    "register_source",
]


class NoDeviceError(DeviceError):
    """The device is not connected (e.g. the PICO SDK returns all zeros)."""


class StaleSampleError(DeviceError):
    """The device repeated an old sample (its timestamp did not advance)."""


@dataclass(frozen=True)
class Emission:
    """A message for one topic; ``fields`` fill the key's placeholders (``side``)."""

    topic: Topic
    msg: Message
    fields: dict[str, str] = field(default_factory=dict)


# Imported on first use: `import services.capture` stays light (no MuJoCo, no OpenCV, no SDK).
_SOURCES: Registry[Source] = Registry(
    ("capture source", "sources"),
    (
        "services.capture.camera",
        "services.capture.gripper",
        "services.capture.pico",
        "services.capture.sim",
        "services.capture.task",
    ),
)
#: Class decorator ``@register_source(name, ConfigType)``: ``make_source(config)`` builds it.
register_source = _SOURCES.register
available_sources = _SOURCES.available
#: Build the source of a config (SimConfig, TaskConfig, PicoConfig, GripperConfig, CameraConfig);
#: ConfigError lists the registered ones.
make_source = _SOURCES.make


C = TypeVar("C")


class Source(ABC, Generic[C]):
    """A producer of capture messages, built from its config (its registered
    ``config_type``'s defaults when none is given).

    Attributes:
        cfg: The source's config.
        state: ``"running"``, ``"no device"``, ``"stale"`` ... shown in the heartbeat.
        last_error: Text of the most recent rejected sample ("" when none).
    """

    name: ClassVar[str] = ""
    config_type: ClassVar[type]

    def __init__(self, cfg: C | None = None) -> None:
        self.cfg: C = cfg if cfg is not None else self.config_type()
        self.state = "disconnected"
        self.last_error = ""
        self.errors: dict[str, int] = {}

    @abstractmethod
    def connect(self) -> None:
        """Open the device (or build the simulation); idempotent."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the device; idempotent."""

    @abstractmethod
    def poll(self, now_ns: int) -> list[Emission]:
        """Messages produced since the last call; never blocks for long.

        Rejected samples (no device, stale, invalid) are counted in :attr:`errors` and
        produce no message.
        """

    def info(self) -> dict[str, Any]:
        """Scalar figures for the heartbeat (rates, counts)."""
        return {}

    def episode(self) -> dict[str, Any] | None:
        """Fields of the recorder's ``start`` command (:mod:`common.recording`) when this
        source's run is one recorded episode (a scripted task demonstration); None
        (default): the operator starts and stops episodes."""
        return None

    def outcome(self) -> dict[str, Any] | None:
        """Once this source's episode is over, the fields of the recorder's ``stop``
        command (its result); None while it runs, and for sources without an episode."""
        return None

    def probe(self) -> list[tuple[str, str]]:
        """Each device this source opens and what opening it gave: ``(device, "ok")`` or
        ``(device, "ErrorClass: message")``; opens and releases them, publishes nothing
        (``python -m services.capture ... --dry-run``). Default: the whole source, by
        :meth:`connect` and :meth:`disconnect`."""
        try:
            self.connect()
        except BifrostError as err:
            return [(self.name, f"{type(err).__name__}: {err}")]
        self.disconnect()
        return [(self.name, "ok")]

    def count_error(self, err: Exception) -> None:
        name = type(err).__name__
        self.errors[name] = self.errors.get(name, 0) + 1
        self.last_error = str(err)

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()
