"""``pico`` source: PICO 4 body and controller tracking through XRoboToolkit.

Needs the optional ``xrobotoolkit-sdk`` package (PyPI wheels for manylinux_2_34
x86_64/aarch64) and the XRoboToolkit PC service running. Conversion and validity
checks live in :mod:`services.capture.pico_convert` (testable without the SDK).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError
from common.messages import KeypointFrame
from common.topics import KEYPOINTS
from services.capture.pico_convert import PicoCalibration, PicoGate, PicoSample
from services.capture.source import (
    DeviceError,
    Emission,
    NoDeviceError,
    Source,
    StaleSampleError,
    register_source,
)

__all__ = ["PicoConfig", "PicoSource"]


@dataclass(frozen=True)
class PicoConfig:
    """Settings of the ``pico`` source.

    Attributes:
        num_keypoints: 5 (K5) or 7 (K7, SMPL knees added).
        calibration: Frame offsets of the rig.
        max_age_s: Older samples are rejected as stale [s].
    """

    num_keypoints: int = 5
    calibration: PicoCalibration = field(default_factory=PicoCalibration)
    max_age_s: float = 0.1


@register_source("pico", PicoConfig)
class PicoSource(Source):
    """Keypoints from the PICO headset, controllers and body trackers."""

    def __init__(self, cfg: PicoConfig | None = None):
        super().__init__()
        self.cfg = cfg or PicoConfig()
        self.gate = PicoGate(self.cfg.num_keypoints, self.cfg.calibration, self.cfg.max_age_s)
        self._xrt = None

    def connect(self) -> None:
        if self._xrt is not None:
            return
        try:
            # The optional extra "pico", absent where type checks run.
            import xrobotoolkit_sdk as xrt  # pyright: ignore[reportMissingImports]
        except ImportError:
            raise ConfigError(
                "the pico source needs the optional package xrobotoolkit-sdk "
                "(pip install xrobotoolkit-sdk; manylinux_2_34 x86_64/aarch64) and the "
                "XRoboToolkit PC service"
            ) from None
        try:
            xrt.init()
        except Exception as err:
            raise DeviceError(
                f"XRoboToolkit SDK init failed: {err}; is the PC service running?"
            ) from None
        self._xrt = xrt
        self.state = "no device"

    def disconnect(self) -> None:
        if self._xrt is not None:
            try:
                self._xrt.close()
            finally:
                self._xrt = None
        self.state = "disconnected"

    def read_sample(self) -> PicoSample:
        xrt = self._xrt
        if xrt is None:
            raise DeviceError("the pico source is not connected")
        body = (
            np.asarray(xrt.get_body_joints_pose(), dtype=float)
            if xrt.is_body_data_available()
            else None
        )
        return PicoSample(
            left_controller=np.asarray(xrt.get_left_controller_pose(), dtype=float),
            right_controller=np.asarray(xrt.get_right_controller_pose(), dtype=float),
            body=body,
            timestamp_ns=int(xrt.get_time_stamp_ns()),
        )

    def poll(self, now_ns: int) -> list[Emission]:
        try:
            pos, quat, stamp = self.gate.process(self.read_sample(), now_ns)
        except NoDeviceError as err:
            self.state = "no device"
            self.count_error(err)
            return []
        except StaleSampleError as err:
            self.state = "stale"
            self.count_error(err)
            return []
        self.state = "running"
        return [
            Emission(
                KEYPOINTS,
                KeypointFrame(
                    stamp_ns=stamp, pos_m=pos, quat=quat, valid=np.ones(len(pos), dtype=bool)
                ),
            )
        ]
