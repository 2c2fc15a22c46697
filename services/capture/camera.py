"""``camera`` source: the handheld grippers' fisheye wrist cameras through OpenCV
``VideoCapture``.

Each camera (device index, video file or stream URL) is read on its own thread and
turned into a :class:`~common.messages.CameraFrame` by :mod:`common.wrist_camera`: the
centre square resized to ``size``×``size``, JPEG, stamped with the grab time minus the
calibrated camera latency (UMI's latency matching) — the robot's wrist cameras
(``services.robot.cameras`` ``camera:opencv``) publish the same image the same way.
"""

from __future__ import annotations

import collections

from common.errors import ConfigError, DeviceError
from common.messages import CameraFrame
from common.topics import WRIST_CAMERA
from common.wrist_camera import CameraConfig, VideoCamera, open_cameras, probe_cameras
from services.capture.source import Emission, Source, register_source

__all__ = ["CameraConfig", "CameraSource"]


@register_source("camera", CameraConfig)
class CameraSource(Source[CameraConfig]):
    """The two wrist cameras."""

    def __init__(self, cfg: CameraConfig | None = None):
        super().__init__(cfg)
        if not self.cfg.specs():
            raise ConfigError("camera source without cameras: set camera.left and/or camera.right")
        self._frames: collections.deque[CameraFrame] = collections.deque(maxlen=64)
        self.cameras: list[VideoCamera] = []

    def connect(self) -> None:
        if self.cameras:
            return
        try:
            self.cameras = open_cameras(self.cfg, self._frames.append)
        except DeviceError:
            self.state = "no device"
            raise
        self.state = "running"

    def probe(self) -> list[tuple[str, str]]:
        """Each camera opened and released."""
        return probe_cameras(self.cfg)

    def disconnect(self) -> None:
        for cam in self.cameras:
            cam.close()
        self.cameras = []
        self.state = "disconnected"

    def poll(self, now_ns: int) -> list[Emission]:
        out = []
        while self._frames:
            f = self._frames.popleft()
            out.append(Emission(WRIST_CAMERA, f, {"side": f.side}))
        return out

    def info(self) -> dict:
        return {f"{c.side}_frames": c.frames for c in self.cameras}
