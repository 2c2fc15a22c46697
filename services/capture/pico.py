"""``pico`` source: PICO 4 body and controller tracking through XRoboToolkit.

Needs the optional extra ``pico`` (``xrobotoolkit-sdk`` 1.1.0, wheels for manylinux_2_34
x86_64/aarch64) and the XRoboToolkit PC service running. Conversion and validity checks
live in :mod:`services.capture.pico_convert`.

The binding (module ``xrobotoolkit_sdk``) calls used, as it defines them: ``init()``,
``close()``, ``get_left_controller_pose()`` / ``get_right_controller_pose()`` (7 floats
``x y z qx qy qz qw``), ``is_body_data_available()``, ``get_body_joints_pose()`` (24 × 7,
SMPL joints) and ``get_time_stamp_ns()``. Without a PC service ``init()`` returns at once
and every pose reads all zeros with timestamp 0, so ``connect`` waits up to
``require_data_s`` for a stream and raises :class:`NoDeviceError` without one. The SDK
is process-global, and a process that exits with it open aborts ("terminate called
without an active exception"): it is closed in every path, ``disconnect``, a failed
``connect``, and at interpreter exit. One PicoSource per process.
"""

from __future__ import annotations

import atexit
import time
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
        require_data_s: ``connect`` waits this long for the PC service to stream, then
            raises NoDeviceError [s]; None: it returns at once and ``poll`` reports
            "no device" until data arrives.
    """

    num_keypoints: int = 5
    calibration: PicoCalibration = field(default_factory=PicoCalibration)
    max_age_s: float = 0.1
    require_data_s: float | None = 2.0


@register_source("pico", PicoConfig)
class PicoSource(Source[PicoConfig]):
    """Keypoints from the PICO headset, controllers and body trackers."""

    def __init__(self, cfg: PicoConfig | None = None):
        super().__init__(cfg)
        self.gate = PicoGate(self.cfg.num_keypoints, self.cfg.calibration, self.cfg.max_age_s)
        self._xrt = None

    def connect(self) -> None:
        """Initialise the SDK and (``require_data_s``) wait for its stream.

        Raises:
            ConfigError: the ``pico`` extra is not installed.
            NoDeviceError: nothing streams within ``require_data_s`` (no PC service, or no
                headset connected to it); the SDK is closed again.
            DeviceError: ``init()`` failed.
        """
        if self._xrt is not None:
            return
        try:
            # The optional extra "pico" (manylinux_2_34 wheels only).
            import xrobotoolkit_sdk as xrt  # pyright: ignore[reportMissingImports]
        except ImportError:
            raise ConfigError(
                "the pico source needs the optional extra pico (pip install "
                "'bifrost[pico]': xrobotoolkit-sdk, manylinux_2_34 x86_64/aarch64) and the "
                "XRoboToolkit PC service"
            ) from None
        try:
            xrt.init()
        except Exception as err:
            raise DeviceError(
                f"XRoboToolkit SDK init failed: {err}; is the PC service running?"
            ) from None
        self._xrt = xrt
        atexit.register(self.disconnect)
        self.state = "no device"
        if self.cfg.require_data_s is None:
            return
        deadline = time.monotonic() + self.cfg.require_data_s
        while not (xrt.get_time_stamp_ns() > 0 or xrt.is_body_data_available()):
            if time.monotonic() > deadline:
                self.disconnect()
                raise NoDeviceError(
                    f"no data from the XRoboToolkit PC service within "
                    f"{self.cfg.require_data_s:g} s (every pose all zeros): no device; is the "
                    "PC service running and the headset connected to it?"
                )
            time.sleep(0.02)

    def probe(self) -> list[tuple[str, str]]:
        name = "pico: the XRoboToolkit PC service on this host (xrobotoolkit_sdk)"
        return [(name, status) for _, status in super().probe()]

    def disconnect(self) -> None:
        if self._xrt is not None:
            atexit.unregister(self.disconnect)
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
