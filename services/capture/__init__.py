"""Capture: robot-free demonstration sources (PICO, grippers, wrist cameras, a simulated
demonstrator).

Sources sit behind one interface (:class:`~services.capture.source.Source`) and are
built by name with :func:`make_source`; nothing heavy is imported here.
"""

from services.capture.source import (
    Emission,
    NoDeviceError,
    Source,
    StaleSampleError,
    available_sources,
    make_source,
    register_source,
)

__all__ = [
    "Emission",
    "NoDeviceError",
    "Source",
    "StaleSampleError",
    "available_sources",
    "make_source",
    "register_source",
]
