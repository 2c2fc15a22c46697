"""Bounds of numeric configuration fields: the one check behind every config's
"these must be > 0 / >= 0" in ``__post_init__``."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from common.errors import ConfigError

__all__ = ["check_bounds"]


def check_bounds(
    cfg: object, *, positive: Iterable[str] = (), nonnegative: Iterable[str] = ()
) -> None:
    """Check that the named fields of ``cfg`` are finite and > 0 or >= 0.

    A field may hold a number or a sequence of numbers (every element is checked). NaN and
    infinity fail both bounds.

    Args:
        cfg: The configuration object (any object with these attributes).
        positive: Names of the fields that must be finite and > 0.
        nonnegative: Names of the fields that must be finite and >= 0.

    Raises:
        ConfigError: naming every field that fails, with its value and its bound.
    """
    bad = [
        f"{name} = {getattr(cfg, name)!r} must be finite and {bound}"
        for names, bound in ((positive, "> 0"), (nonnegative, ">= 0"))
        for name in names
        if not _within(getattr(cfg, name), strict=bound == "> 0")
    ]
    if bad:
        raise ConfigError(f"{type(cfg).__name__}: {'; '.join(bad)}")


def _within(value: object, *, strict: bool) -> bool:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return bool(np.all(np.isfinite(a)) and np.all(a > 0 if strict else a >= 0))
