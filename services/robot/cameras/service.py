"""The simulated wrist cameras: RobotState in, left/right CameraFrames out, on the bus.

Each tick (absolute deadlines at ``rate_hz``) takes the newest robot state younger than
``max_state_age_s``, poses the simulator's scene from its ``sim_qpos`` (robot, fingers,
objects: :mod:`services.robot.cameras.scene`), renders both grippers' wrist cameras,
JPEG-encodes them and publishes them on ``robot/camera/{left,right}`` stamped with the
robot state's stamp: the image shows the world exactly as it was at that instant, so the
pair is synchronized by construction and an observation built from it is time-aligned
with the proprioception. A stale or missing state publishes nothing; the reason is in
the heartbeat.

On a real G1 the capture ``camera`` source publishes the same keys instead; nothing
downstream changes.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from common.bus import Bus, BusConfig
from common.errors import ConfigError, StaleError
from common.lifecycle import stop_on_signals
from common.messages import CameraFrame, now_ns
from common.realtime import Ticker
from common.topics import ROBOT_CAMERA, ROBOT_STATE
from services.robot.cameras.scene import SIDES, SceneConfig, WristCameraScene

__all__ = ["CamerasConfig", "run"]


@dataclass(frozen=True)
class CamerasConfig:
    """The simulated wrist cameras (``python -m services.robot.cameras``).

    Attributes:
        bus: How to reach the bus.
        scene: The render scene: the robot bridge's sim settings, the image size.
        rate_hz: Target image-pair rate [Hz]; under software GL the CPU, not this, may set
            the rate (``benchmarks/task_sim_speed.py`` measures a frame).
        max_state_age_s: A robot state older than this (since it arrived) is not rendered [s].
        jpeg_quality: OpenCV JPEG quality (0-100).
        duration_s: Stop after this long [s]; None runs until SIGINT/SIGTERM.
        heartbeat_period_s: Heartbeat period [s].
        service: Service name (liveliness token, heartbeat key).
    """

    bus: BusConfig = field(default_factory=BusConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    rate_hz: float = 15.0
    max_state_age_s: float = 0.1
    jpeg_quality: int = 90
    duration_s: float | None = None
    heartbeat_period_s: float = 0.5
    service: str = "cameras"

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 120:
            raise ConfigError(f"rate_hz must be in (0, 120] Hz, got {self.rate_hz}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in [0, 100], got {self.jpeg_quality}")


def _p(values, q: float) -> float:
    return float(np.percentile(list(values), q)) if values else 0.0


def run(cfg: CamerasConfig, stop: threading.Event | None = None) -> dict:
    """Render and publish until ``stop`` is set, ``duration_s`` passes or a signal arrives.

    Returns:
        Summary figures (pairs published, pair rate, render/encode and state→publish latencies).
    """
    import cv2

    stop = stop_on_signals(stop)
    scene = WristCameraScene(cfg.scene)
    size = cfg.scene.size_px
    encode_args = [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)]
    render_ms: collections.deque[float] = collections.deque(maxlen=300)  # both cameras
    encode_ms: collections.deque[float] = collections.deque(maxlen=300)
    latency_ms: collections.deque[float] = collections.deque(
        maxlen=300
    )  # state stamp → pair published
    errors: collections.Counter[str] = collections.Counter()
    pairs = 0
    t_first = None
    try:
        with Bus(cfg.bus, cfg.service) as bus:
            state_sub = bus.subscriber(ROBOT_STATE)
            pubs = {side: bus.publisher(ROBOT_CAMERA, side=side) for side in SIDES}
            t_end = None if cfg.duration_s is None else time.monotonic() + cfg.duration_s
            # A render that overran the period re-anchors the deadline rather than burst.
            ticker = Ticker(1.0 / cfg.rate_hz, max_lag_s=0.0, spin_s=0.0)
            last_seq, state_name, last_error = None, "starting", ""
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    state = state_sub.latest(cfg.max_state_age_s)
                    if state.seq == last_seq:
                        raise StaleError(
                            "robot_state (no new sample since the last pair)",
                            state_sub.age_s(),
                            cfg.max_state_age_s,
                        )
                    last_seq = state.seq
                    t0 = time.perf_counter()
                    scene.set_state(state)
                    images = {side: scene.render(side) for side in SIDES}
                    t1 = time.perf_counter()
                    jpegs = {}
                    for side, rgb in images.items():
                        ok, buf = cv2.imencode(
                            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), encode_args
                        )
                        if not ok:
                            raise ConfigError(f"OpenCV could not JPEG-encode the {side} image")
                        jpegs[side] = buf.tobytes()
                    t2 = time.perf_counter()
                    for side in SIDES:
                        pubs[side].put(
                            CameraFrame(
                                stamp_ns=state.stamp_ns,
                                side=side,
                                width=size,
                                height=size,
                                data=jpegs[side],
                            )
                        )
                    render_ms.append((t1 - t0) * 1e3)
                    encode_ms.append((t2 - t1) * 1e3)
                    latency_ms.append((now_ns() - state.stamp_ns) * 1e-6)
                    pairs += 1
                    t_first = t_first or time.monotonic()
                    state_name, last_error = "running", ""
                except StaleError as err:
                    errors["StaleError"] += 1
                    state_name, last_error = "stale", f"not rendering: {err}"
                except ConfigError as err:  # a state the scene cannot take (not its model)
                    errors[type(err).__name__] += 1
                    state_name, last_error = "error", f"not rendering: {err}"
                bus.heartbeat(
                    state_name,
                    period_s=cfg.heartbeat_period_s,
                    last_error=last_error,
                    errors=dict(errors),
                    rates_hz={
                        "pairs": pubs["left"].rate.rate_hz(),
                        "robot_state": state_sub.rate.rate_hz(),
                    },
                    latencies_ms={
                        "render_pair_p50": _p(render_ms, 50),
                        "encode_pair_p50": _p(encode_ms, 50),
                        "state_to_publish_p50": _p(latency_ms, 50),
                        "state_to_publish_p99": _p(latency_ms, 99),
                    },
                    info={
                        "pairs": pairs,
                        "overruns": ticker.overruns,
                        "target_rate_hz": cfg.rate_hz,
                        "size_px": size,
                    },
                )
                ticker.wait(stop)
            elapsed = time.monotonic() - t_first if t_first else 0.0
            summary = {
                "pairs": pairs,
                "pair_rate_hz": (pairs - 1) / elapsed if elapsed > 0 else 0.0,
                "target_rate_hz": cfg.rate_hz,
                "overruns": ticker.overruns,
                "render_pair_ms_p50": _p(render_ms, 50),
                "render_pair_ms_p99": _p(render_ms, 99),
                "encode_pair_ms_p50": _p(encode_ms, 50),
                "state_to_publish_ms_p50": _p(latency_ms, 50),
                "state_to_publish_ms_p99": _p(latency_ms, 99),
                "errors": dict(errors),
            }
            bus.heartbeat(
                "stopped",
                force=True,
                info={k: v for k, v in summary.items() if not isinstance(v, dict)},
            )
    finally:
        scene.close()
    return summary
