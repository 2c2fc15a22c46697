"""``camera`` source: fisheye wrist cameras through OpenCV ``VideoCapture``.

Each camera (device index, video file or stream URL) is read on its own thread; frames
are centre-cropped to a square, resized to ``size``×``size`` and JPEG-encoded. The stamp
is the wall-clock time the frame was grabbed minus the calibrated camera latency
(UMI's latency matching), i.e. when the scene looked like the image.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError
from common.messages import CameraFrame
from common.realtime import Ticker
from common.topics import WRIST_CAMERA
from services.capture.source import DeviceError, Emission, Source, register_source

__all__ = ["CameraConfig", "CameraSource", "square_resize"]

SIDES = ("left", "right")


def square_resize(bgr: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop to a square and resize to ``size``×``size``."""
    import cv2

    h, w = bgr.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = bgr[y0 : y0 + side, x0 : x0 + side]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class CameraConfig:
    """Settings of the ``camera`` source.

    Attributes:
        left: Left wrist camera: a device index ("0"), a video file or a URL; "" for none.
        right: Right wrist camera, likewise.
        latency_s: Calibrated camera latency subtracted from the grab time [s].
        size: Output image side [px].
        jpeg_quality: JPEG quality (0-100).
        file_fps: Play video files at this rate [Hz] (0: the file's own rate); files loop.
    """

    left: str = "0"
    right: str = "1"
    latency_s: float = 0.0
    size: int = 224
    jpeg_quality: int = 90
    file_fps: float = 0.0


class _Camera:
    def __init__(self, side: str, spec: str, cfg: CameraConfig, out: collections.deque):
        self.side, self.spec, self.cfg, self.out = side, spec, cfg, out
        self.frames = 0
        self.error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap = None
        self._is_file = False

    def open(self) -> None:
        import cv2

        src: int | str = int(self.spec) if self.spec.isdigit() else self.spec
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            raise DeviceError(
                f"{self.side} camera {self.spec!r} cannot be opened (device index, file or URL)"
            )
        self._cap = cap
        self._is_file = isinstance(src, str) and "://" not in src
        self._thread = threading.Thread(target=self._loop, name=f"camera-{self.side}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._cap is not None:
            self._cap.release()

    def _loop(self) -> None:
        import cv2

        cap = self._cap
        assert cap is not None  # open() sets it before it starts this thread
        fps = self.cfg.file_fps or (cap.get(cv2.CAP_PROP_FPS) or 30.0)
        ticker = Ticker(1.0 / fps, spin_s=0.0) if self._is_file else None  # a file plays at fps
        params = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.cfg.jpeg_quality)]
        while not self._stop.is_set():
            ok = cap.grab()
            grabbed = time.time_ns()
            if not ok and self._is_file:
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # loop the file
                continue
            ok, frame = cap.retrieve() if ok else (False, None)
            if not ok or frame is None:
                self.error = f"{self.side} camera {self.spec!r} delivered no frame"
                self._stop.wait(0.1)
                continue
            img = square_resize(frame, self.cfg.size)
            ok, jpg = cv2.imencode(".jpg", img, params)
            if ok:
                stamp = max(0, grabbed - int(self.cfg.latency_s * 1e9))
                self.out.append(
                    CameraFrame(
                        stamp_ns=stamp,
                        side=self.side,
                        width=self.cfg.size,
                        height=self.cfg.size,
                        data=jpg.tobytes(),
                    )
                )
                self.frames += 1
            if ticker is not None:
                ticker.wait(self._stop)


@register_source("camera", CameraConfig)
class CameraSource(Source):
    """The two wrist cameras."""

    def __init__(self, cfg: CameraConfig | None = None):
        super().__init__()
        self.cfg = cfg or CameraConfig()
        if not (self.cfg.left or self.cfg.right):
            raise ConfigError("camera source without cameras: set camera.left and/or camera.right")
        self._frames: collections.deque[CameraFrame] = collections.deque(maxlen=64)
        self.cameras = [
            _Camera(side, spec, self.cfg, self._frames)
            for side, spec in zip(SIDES, (self.cfg.left, self.cfg.right), strict=True)
            if spec
        ]

    def connect(self) -> None:
        try:
            for cam in self.cameras:
                if cam._cap is None:
                    cam.open()
        except DeviceError:
            self.disconnect()
            self.state = "no device"
            raise
        self.state = "running"

    def disconnect(self) -> None:
        for cam in self.cameras:
            cam.close()
        self.state = "disconnected"

    def poll(self, now_ns: int) -> list[Emission]:
        out = []
        while self._frames:
            f = self._frames.popleft()
            out.append(Emission(WRIST_CAMERA, f, {"side": f.side}))
        return out

    def info(self) -> dict:
        return {f"{c.side}_frames": c.frames for c in self.cameras}
