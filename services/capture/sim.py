"""``sim`` source: the scripted demonstrator with rendered wrist cameras.

Keypoints and gripper widths come from :class:`~services.capture.demonstrator.Demonstrator`
at every poll (the capture loop's 90 Hz). Wrist images are rendered on a thread of their
own at up to ``camera_hz`` from cameras on two free-floating grippers that follow the TCP
keypoints (:class:`~services.capture.sim_scene.WristScene`), so rendering never delays
keypoints; each image is stamped with the instant whose pose it shows. When rendering
cannot keep up the image rate drops (reported as ``camera_hz`` in the heartbeat), the
keypoint rate does not.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

from common.errors import ConfigError
from common.messages import CameraFrame
from common.realtime import Ticker
from common.topics import WRIST_CAMERA
from common.wrist_camera import jpeg_frame
from services.capture.demonstrator import Demonstrator, pose_emissions
from services.capture.source import Emission, Source, register_source

__all__ = ["SimConfig", "SimSource"]


@dataclass(frozen=True)
class SimConfig:
    """Settings of the simulated demonstrator.

    Attributes:
        num_keypoints: 5 (K5) or 7 (K7).
        cameras: Render wrist images (off: keypoints and grippers only).
        camera_hz: Target image rate per camera [Hz].
        image_size: Image side [px].
        jpeg_quality: JPEG quality (0-100).
        time_scale: Demonstrator speed (1: real time).
    """

    num_keypoints: int = 5
    cameras: bool = True
    camera_hz: float = 30.0
    image_size: int = 224
    jpeg_quality: int = 90
    time_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.num_keypoints not in (5, 7):
            raise ConfigError(
                f"num_keypoints {self.num_keypoints} is not valid; valid: 5 (K5), 7 (K7)"
            )
        if self.camera_hz <= 0:
            raise ConfigError("camera_hz must be positive")


@register_source("sim", SimConfig)
class SimSource(Source[SimConfig]):
    """The scripted demonstrator (keypoints, grippers, rendered wrist images)."""

    def __init__(self, cfg: SimConfig | None = None):
        super().__init__(cfg)
        self.demo = Demonstrator(self.cfg.num_keypoints)
        self._t0_ns = 0
        self._frames: collections.deque[CameraFrame] = collections.deque(maxlen=64)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.rendered = 0
        self.render_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._render_times: collections.deque[float] = collections.deque(maxlen=200)
        self.render_error = ""

    def demo_time_s(self, now_ns: int) -> float:
        return (now_ns - self._t0_ns) * 1e-9 * self.cfg.time_scale

    def connect(self) -> None:
        if self.state == "running":
            return
        self._t0_ns = time.time_ns()
        self._stop.clear()
        if self.cfg.cameras:
            ready = threading.Event()
            self._thread = threading.Thread(
                target=self._render_loop, args=(ready,), name="sim-render", daemon=True
            )
            self._thread.start()
            ready.wait(30.0)
            if self.render_error:
                raise ConfigError(
                    f"wrist-camera rendering failed: {self.render_error}; rendering needs "
                    f"MUJOCO_GL=egl (or osmesa) on a headless machine, or set sim.cameras=False"
                )
        self.state = "running"

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.state = "disconnected"

    def poll(self, now_ns: int) -> list[Emission]:
        pose = self.demo.pose_at(self.demo_time_s(now_ns))
        out = pose_emissions(pose, now_ns, pose.grip_m)
        while self._frames:
            frame = self._frames.popleft()
            out.append(Emission(WRIST_CAMERA, frame, {"side": frame.side}))
        return out

    def camera_rate_hz(self) -> float:
        """Achieved image rate per camera over the last frames [Hz]."""
        t = self._render_times
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 and t[-1] > t[0] else 0.0

    def info(self) -> dict:
        ms = sorted(self.render_ms)
        return {
            "camera_hz": round(self.camera_rate_hz(), 2),
            "rendered": self.rendered,
            "render_ms_median": ms[len(ms) // 2] if ms else 0.0,
        }

    def _render_loop(self, ready: threading.Event) -> None:
        from services.capture.sim_scene import WristScene

        try:
            scene = WristScene(self.cfg.image_size)
        except Exception as err:  # no GL: reported by connect()
            self.render_error = f"{type(err).__name__}: {err}"
            ready.set()
            return
        ready.set()
        # Behind: render as fast as possible, without a burst to catch up.
        ticker = Ticker(1.0 / self.cfg.camera_hz, max_lag_s=0.0, spin_s=0.0)
        try:
            while not self._stop.is_set():
                stamp = time.time_ns()
                t_render = time.perf_counter()
                pose = self.demo.pose_at(self.demo_time_s(stamp))
                idx = {kp.value: i for i, kp in enumerate(self.demo.layout)}
                for side in ("left", "right"):
                    i = idx[f"{side}_tcp"]
                    scene.set_gripper(
                        side, pose.pos_m[i], pose.quat[i], pose.grip_m[0 if side == "left" else 1]
                    )
                for side in ("left", "right"):
                    rgb = scene.render(side)
                    self._frames.append(jpeg_frame(rgb, side, stamp, self.cfg.jpeg_quality))
                self.rendered += 1
                self.render_ms.append((time.perf_counter() - t_render) * 1e3)
                self._render_times.append(time.monotonic())
                ticker.wait(self._stop)
        finally:
            scene.close()
