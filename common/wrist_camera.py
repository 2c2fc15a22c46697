"""The wrist cameras' image path, shared by the handheld cameras (``services.capture``'s
``camera`` source) and the robot's (``services.robot.cameras`` ``camera:opencv``).

Both rigs carry the same camera (a UMI-style fisheye whose image circle is centred in the
sensor), so both publish the same image of it:

* Crop: the centre square of the frame, resized to ``size``×``size`` (``cv2.INTER_AREA``,
  :func:`square_resize`): the same view the simulated cameras render through
  :class:`world.fisheye.FisheyeLens` at ``size_px``.
* Stamp: the wall-clock time the frame was grabbed minus the calibrated camera latency
  (UMI's latency matching; ``python -m services.policy.calibrate camera`` measures it),
  ``stamp_ns = grab_ns - latency_s · 1e9`` (:func:`latency_stamp_ns`): when the scene
  looked like the image.
* Message: a JPEG :class:`~common.messages.CameraFrame` (``width == height == size``).

Each camera (device index, video file or stream URL) is read on its own thread
(:class:`VideoCamera`); a video file plays at ``file_fps`` (or its own rate) and loops.
A camera that cannot be opened raises :class:`~common.errors.DeviceError` and delivers
nothing; one that stops delivering frames sets :attr:`VideoCamera.error`.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError, DeviceError
from common.messages import CameraFrame
from common.realtime import Ticker

__all__ = [
    "SIDES",
    "CameraConfig",
    "VideoCamera",
    "encode_jpeg",
    "jpeg_frame",
    "latency_stamp_ns",
    "open_cameras",
    "probe_cameras",
    "square_resize",
]

SIDES = ("left", "right")


@dataclass(frozen=True)
class CameraConfig:
    """The two wrist cameras.

    Attributes:
        left: Left wrist camera: a device index ("0"), a video file or a URL; "" for none.
        right: Right wrist camera, likewise.
        latency_s: Calibrated camera latency subtracted from the grab time [s]
            (``LatencyCalibration.camera_s``).
        size: Output image side [px] (the policy's 224).
        jpeg_quality: JPEG quality (0-100).
        file_fps: Play video files at this rate [Hz] (0: the file's own rate); files loop.
    """

    left: str = "0"
    right: str = "1"
    latency_s: float = 0.0
    size: int = 224
    jpeg_quality: int = 90
    file_fps: float = 0.0

    def __post_init__(self) -> None:
        if not 16 <= self.size <= 2048:
            raise ConfigError(f"camera size must be in [16, 2048] px, got {self.size}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in [0, 100], got {self.jpeg_quality}")
        if not 0 <= self.latency_s <= 10:
            raise ConfigError(f"camera latency_s must be in [0, 10] s, got {self.latency_s}")

    def specs(self) -> dict[str, str]:
        """The configured cameras, side → spec (sides set to "" left out)."""
        return {s: spec for s, spec in zip(SIDES, (self.left, self.right), strict=True) if spec}


def square_resize(bgr: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop to a square and resize to ``size``×``size``."""
    import cv2

    h, w = bgr.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = bgr[y0 : y0 + side, x0 : x0 + side]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def latency_stamp_ns(grab_ns: int, latency_s: float) -> int:
    """When the scene looked like a frame grabbed at ``grab_ns`` [ns, wall clock]."""
    return max(0, grab_ns - int(latency_s * 1e9))


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of a BGR image.

    Raises:
        ConfigError: OpenCV could not encode it.
    """
    import cv2

    ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ConfigError(f"OpenCV could not JPEG-encode a {bgr.shape} image")
    return buf.tobytes()


def jpeg_frame(rgb: np.ndarray, side: str, stamp_ns: int, quality: int) -> CameraFrame:
    """The JPEG :class:`~common.messages.CameraFrame` of an RGB image (a rendered view:
    MuJoCo's and :class:`world.camera.WristCamera`'s channel order), stamped ``stamp_ns``.

    Raises:
        ConfigError: OpenCV could not encode it.
    """
    height, width = rgb.shape[:2]
    data = encode_jpeg(np.ascontiguousarray(rgb[..., ::-1]), quality)
    return CameraFrame(stamp_ns=stamp_ns, side=side, width=width, height=height, data=data)


class VideoCamera:
    """One camera read on its own thread; each frame goes to ``on_frame`` as a CameraFrame.

    Args:
        side: "left" or "right".
        spec: Device index, video file or URL.
        cfg: Crop size, latency, JPEG quality, file rate.
        on_frame: Called from the camera's thread with each frame.
    """

    def __init__(
        self, side: str, spec: str, cfg: CameraConfig, on_frame: Callable[[CameraFrame], None]
    ):
        self.side, self.spec, self.cfg, self.on_frame = side, spec, cfg, on_frame
        self.frames = 0
        self.error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap = None
        self._is_file = False

    @property
    def name(self) -> str:
        return f"{self.side} camera {self.spec!r}"

    def open(self) -> None:
        """Open the device (:meth:`start` starts reading it).

        Raises:
            DeviceError: it cannot be opened (no such device, file or stream).
        """
        import cv2

        src: int | str = int(self.spec) if self.spec.isdigit() else self.spec
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"{self.name} cannot be opened (device index, file or URL)")
        self._cap = cap
        self._is_file = isinstance(src, str) and "://" not in src

    def start(self) -> None:
        """Read frames on the camera's own thread until :meth:`close`."""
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
        while not self._stop.is_set():
            ok = cap.grab()
            grabbed = time.time_ns()
            if not ok and self._is_file:
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # loop the file
                continue
            ok, frame = cap.retrieve() if ok else (False, None)
            if not ok or frame is None:
                self.error = f"{self.name} delivered no frame"
                self._stop.wait(0.1)
                continue
            try:
                data = encode_jpeg(square_resize(frame, self.cfg.size), self.cfg.jpeg_quality)
            except ConfigError as err:
                self.error = f"{self.name}: {err}"
                continue
            self.error = ""
            self.on_frame(
                CameraFrame(
                    stamp_ns=latency_stamp_ns(grabbed, self.cfg.latency_s),
                    side=self.side,
                    width=self.cfg.size,
                    height=self.cfg.size,
                    data=data,
                )
            )
            self.frames += 1
            if ticker is not None:
                ticker.wait(self._stop)


def open_cameras(cfg: CameraConfig, on_frame: Callable[[CameraFrame], None]) -> list[VideoCamera]:
    """Open every configured camera, then start reading them: all or none (no frame comes
    from any until every one is open).

    Raises:
        ConfigError: no camera is configured.
        DeviceError: a camera cannot be opened (those already open are closed again).
    """
    specs = cfg.specs()
    if not specs:
        raise ConfigError("no wrist camera configured: set left and/or right")
    cams = [VideoCamera(side, spec, cfg, on_frame) for side, spec in specs.items()]
    with contextlib.ExitStack() as opened:  # a failed open closes those already open
        for cam in cams:
            cam.open()
            opened.callback(cam.close)
        opened.pop_all()
    for cam in cams:
        cam.start()
    return cams


def probe_cameras(cfg: CameraConfig) -> list[tuple[str, str]]:
    """Each configured camera opened and released: ``(name, "ok")`` or ``(name, "Error: why")``."""
    out = []
    for side, spec in cfg.specs().items():
        cam = VideoCamera(side, spec, cfg, lambda _frame: None)
        try:
            cam.open()
        except DeviceError as err:
            out.append((cam.name, f"{type(err).__name__}: {err}"))
            continue
        cam.close()
        out.append((cam.name, "ok"))
    return out or [("wrist cameras", "ConfigError: no camera configured (left and right are '')")]
