"""Bounds of numeric configuration fields, declared with the field and checked by one
function.

A dataclass field declares its bound in its annotation::

    @dataclass(frozen=True)
    class Cfg:
        rate_hz: Positive[float] = 50.0  # finite and > 0
        slack_m: NonNegative[float] = 0.05  # finite and >= 0
        gains: NonNegative[tuple[float, ...]] = (1.0, 2.0)  # every element >= 0

        def __post_init__(self) -> None:
            check_bounds(self)

``Positive[T]`` is ``Annotated[T, Bound(strict=True)]``: type checkers and tyro see ``T``.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Annotated, TypeVar

import numpy as np

from common.errors import ConfigError

__all__ = ["Bound", "NonNegative", "Positive", "check_bounds"]

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Bound:
    """A field's lower bound: finite and > 0 (``strict``) or finite and >= 0."""

    strict: bool

    def __str__(self) -> str:
        return "> 0" if self.strict else ">= 0"

    def holds(self, value: object) -> bool:
        """Whether ``value`` (a number or a sequence of numbers, every element checked) is
        finite and within the bound; NaN, infinity and non-numbers fail."""
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return False
        return bool(np.all(np.isfinite(a)) and np.all(a > 0 if self.strict else a >= 0))


Positive = Annotated[T, Bound(strict=True)]
NonNegative = Annotated[T, Bound(strict=False)]


def check_bounds(cfg: object) -> None:
    """Check the fields of the dataclass ``cfg`` against the bounds they declare
    (``Positive[...]``, ``NonNegative[...]``).

    Raises:
        ConfigError: naming every field that fails, with its value and its bound.
    """
    bad = [
        f"{name} = {getattr(cfg, name)!r} must be finite and {bound}"
        for name, bound in _declared(type(cfg))
        if not bound.holds(getattr(cfg, name))
    ]
    if bad:
        raise ConfigError(f"{type(cfg).__name__}: {'; '.join(bad)}")


@functools.cache
def _declared(cls: type) -> tuple[tuple[str, Bound], ...]:
    """(field name, bound) of every field of the dataclass ``cls`` that declares one."""
    if not dataclasses.is_dataclass(cls):
        return ()
    hints = typing.get_type_hints(cls, include_extras=True)
    return tuple(
        (f.name, meta)
        for f in dataclasses.fields(cls)
        for meta in getattr(hints[f.name], "__metadata__", ())
        if isinstance(meta, Bound)
    )
