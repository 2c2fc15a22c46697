"""Backends chosen by name: one small registry type for robots, trackers and sources.

A backend module registers its class with the decorator; the built-in modules are
imported on first use (``load_builtins``) so that importing a package stays light.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, TypeVar

from common.errors import ConfigError

__all__ = ["Registry"]

T = TypeVar("T")
C = TypeVar("C", bound=type)


class Registry(Generic[T]):
    """Name → factory.

    Args:
        kind: What the entries are, singular and plural ("robot backend", "backends"),
            for error messages that list the valid choices.
        load_builtins: Imports the modules whose classes register themselves.
    """

    def __init__(self, kind: tuple[str, str], load_builtins: Callable[[], None]):
        self._kind, self._plural = kind
        self._load = load_builtins
        self._entries: dict[str, Callable[..., T]] = {}

    def register(self, name: str) -> Callable[[C], C]:
        """Class decorator: make a class constructible as ``make(name, ...)``; sets ``cls.name``."""

        def deco(cls: C) -> C:
            self._entries[name] = cls
            cls.name = name  # type: ignore[attr-defined]
            return cls

        return deco

    def available(self) -> tuple[str, ...]:
        self._load()
        return tuple(sorted(self._entries))

    def make(self, name: str, **kwargs: Any) -> T:
        """Build the entry registered as ``name``.

        Raises:
            ConfigError: no such entry; the message lists the registered ones.
        """
        self._load()
        try:
            factory = self._entries[name]
        except KeyError:
            raise ConfigError(
                f"{self._kind} {name!r} does not exist; available {self._plural}: "
                f"{', '.join(sorted(self._entries))}"
            ) from None
        return factory(**kwargs)
