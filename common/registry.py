"""Backends chosen by their config's type: one small registry for robots, trackers,
retargeters and capture sources.

Each backend has a frozen config dataclass; a service's config holds a union of them,
which tyro turns into subcommands (``robot:mujoco``, ``robot:unitree``), so every
backend's settings are reachable from the command line and the deploy profiles. The
backend class registers itself for its config type with the decorator, and
``make(config)`` builds the backend of ``type(config)``: no name lookup, no if/elif.
The modules of the built-in backends are named (``builtins``) and imported on first use, so
that importing a package stays light.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from common.errors import ConfigError

__all__ = ["Registry"]

T = TypeVar("T")
C = TypeVar("C", bound=type)


class Registry(Generic[T]):
    """Config type → backend class.

    Args:
        kind: What the entries are, singular and plural ("robot backend", "backends"),
            for error messages that list the valid choices.
        builtins: The modules whose classes register themselves, imported on the first
            :meth:`available` or :meth:`make`.
    """

    def __init__(self, kind: tuple[str, str], builtins: tuple[str, ...]):
        self._kind, self._plural = kind
        self._builtins = builtins
        self._entries: dict[type, Any] = {}

    def register(self, name: str, config_type: type) -> Callable[[C], C]:
        """Class decorator: ``make(config)`` builds the class for a ``config_type`` config;
        sets ``cls.name`` (the backend's name in subcommands, heartbeats and logs) and
        ``cls.config_type``."""

        def deco(cls: C) -> C:
            self._entries[config_type] = cls
            cls.name = name  # type: ignore[attr-defined]
            cls.config_type = config_type  # type: ignore[attr-defined]
            return cls

        return deco

    def _load_builtins(self) -> None:
        for module in self._builtins:
            importlib.import_module(module)

    def available(self) -> tuple[str, ...]:
        """The registered backends' names, sorted."""
        self._load_builtins()
        return tuple(sorted(cls.name for cls in self._entries.values()))

    def make(self, config: Any, **kwargs: Any) -> T:
        """Build the backend registered for ``type(config)``: ``cls(config, **kwargs)``.

        Raises:
            ConfigError: no backend takes this config type; the message lists the
                registered backends and their config types.
        """
        self._load_builtins()
        try:
            cls = self._entries[type(config)]
        except KeyError:
            entries = sorted(self._entries.items(), key=lambda e: e[1].name)
            valid = ", ".join(f"{cls.name} ({cfg.__name__})" for cfg, cls in entries)
            raise ConfigError(
                f"no {self._kind} takes a {type(config).__name__}; "
                f"available {self._plural}: {valid}"
            ) from None
        return cls(config, **kwargs)
