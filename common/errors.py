"""Every error bifrost raises on purpose derives from :class:`BifrostError`.

Messages say what was wrong and what the valid choices are, so the person reading a
log knows what to do. Decoders raise the :class:`MessageError` family; services count
them per class name (``type(err).__name__``) in their heartbeats.
"""

from __future__ import annotations

__all__ = [
    "AssetError",
    "BifrostError",
    "ConfigError",
    "DecodeError",
    "DeviceError",
    "ForeignSourceError",
    "FrameError",
    "FutureStampError",
    "MessageError",
    "NonFiniteError",
    "OutOfOrderError",
    "QuaternionError",
    "RetargetError",
    "SchemaError",
    "ShapeError",
    "StaleError",
    "StaleStampError",
]


class BifrostError(Exception):
    """Root of all bifrost errors."""


class AssetError(BifrostError):
    """A robot model or weight file is missing or does not verify."""


class ConfigError(BifrostError):
    """A configuration value is invalid (unknown name, bad profile, ...)."""


class DeviceError(BifrostError):
    """A device (camera, headset, gripper) failed or delivered a sample that must not become a
    message."""


class FrameError(BifrostError):
    """A frame, keypoint or joint name does not exist."""


class RetargetError(BifrostError):
    """SKR got keypoints it cannot retarget (missing, unreachable)."""


class MessageError(BifrostError):
    """A bus message failed validation; it is dropped and counted, never used."""


class DecodeError(MessageError):
    """The bytes are not a msgpack map of the expected layout."""


class SchemaError(MessageError):
    """Unknown schema name or unsupported schema version."""


class ShapeError(MessageError):
    """An array has the wrong shape or dtype."""


class NonFiniteError(MessageError):
    """An array holds NaN or inf."""


class QuaternionError(MessageError):
    """A quaternion is not of unit norm (zero quaternions included)."""


class StaleError(BifrostError):
    """The newest sample is older than the reader's max age."""

    def __init__(self, what: str, age_s: float, max_age_s: float):
        super().__init__(
            f"{what} is stale: {age_s * 1e3:.1f} ms old, max age {max_age_s * 1e3:.1f} ms"
        )
        self.what = what
        self.age_s = age_s
        self.max_age_s = max_age_s


class FutureStampError(MessageError):
    """A message is stamped ahead of the receiver's clock by more than the tolerance (a skewed
    sender clock)."""


class StaleStampError(StaleError):
    """A message's own stamp is older than the receiver's max age (a replay, a clock behind)."""


class ForeignSourceError(MessageError):
    """A message on a control key comes from a sender other than the one the receiver trusts."""


class OutOfOrderError(MessageError):
    """A message is not newer than the last one accepted from its stream."""
