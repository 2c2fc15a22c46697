"""The robot's wrist cameras: left/right CameraFrames on ``robot/camera/{left,right}``.

The backend is a subcommand with its own settings, the way the robot bridge's is:

* ``camera:sim`` (the default): the simulated cameras. Each tick (absolute deadlines at
  ``rate_hz``) takes the newest robot state younger than ``max_state_age_s``, poses the
  simulator's scene from its ``sim_qpos`` (robot, fingers, objects:
  :mod:`services.robot.cameras.scene`), renders both grippers' wrist cameras through the
  fisheye lens model, JPEG-encodes them and publishes them stamped with the robot
  state's stamp: the image shows the world exactly as it was at that instant, so the pair
  is synchronized by construction. A stale or missing state publishes nothing; the
  reason is in the heartbeat.
* ``camera:opencv``: the real G1's wrist cameras, OpenCV ``VideoCapture`` devices on the
  robot host, read and stamped exactly as the handheld cameras are
  (:mod:`common.wrist_camera`: centre square crop, ``size`` px, JPEG, grab time minus the
  calibrated latency). Every frame is published as it arrives (the cameras' own rate;
  ``rate_hz`` and ``max_state_age_s`` do not apply): the two cameras are not
  synchronized, and the policy pairs the frames by stamp (``max_pair_skew_s``). A camera
  that cannot be opened raises :class:`~common.errors.DeviceError` (``run`` publishes
  nothing, the heartbeat says "no device"); one that stops delivering frames publishes
  nothing and its heartbeat state is "no frames".

Both publish the same message: a JPEG :class:`~common.messages.CameraFrame` of the same
side, size and crop, stamped at the instant the image shows; nothing downstream changes.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro

from common.bus import Bus, BusConfig
from common.errors import ConfigError, DeviceError, StaleError
from common.lifecycle import stop_on_signals
from common.messages import CameraFrame, now_ns
from common.realtime import Ticker
from common.topics import ROBOT_CAMERA, ROBOT_STATE
from common.wrist_camera import CameraConfig, jpeg_frame, open_cameras
from services.robot.cameras.scene import SceneConfig, WristCameraScene
from world.mount import SIDES

__all__ = ["CameraBackendConfig", "CamerasConfig", "run"]

#: The camera backend: a subcommand per backend (``camera:sim``, rendered from the
#: simulator's state; ``camera:opencv``, the real cameras), each with its own settings.
CameraBackendConfig = (
    Annotated[SceneConfig, tyro.conf.subcommand("sim")]
    | Annotated[CameraConfig, tyro.conf.subcommand("opencv")]
)


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class CamerasConfig:
    """The robot's wrist cameras (``python -m services.robot.cameras [camera:sim|camera:opencv]``).

    Attributes:
        bus: How to reach the bus.
        camera: The backend and its settings: the simulated cameras (``camera:sim``: the
            robot bridge's sim settings, image size) or the real ones (``camera:opencv``:
            devices, latency, size).
        rate_hz: Sim: target image-pair rate [Hz]; under software GL the CPU, not this, may
            set the rate (``benchmarks/task_sim_speed.py`` measures a frame).
        max_state_age_s: Sim: a robot state older than this (since it arrived) is not
            rendered [s].
        duration_s: Stop after this long [s]; None runs until SIGINT/SIGTERM.
        heartbeat_period_s: Heartbeat period [s].
        service: Service name (liveliness token, heartbeat key).
    """

    bus: BusConfig = field(default_factory=BusConfig)
    camera: CameraBackendConfig = field(default_factory=SceneConfig)
    rate_hz: float = 15.0
    max_state_age_s: float = 0.1
    duration_s: float | None = None
    heartbeat_period_s: float = 0.5
    service: str = "cameras"

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 120:
            raise ConfigError(f"rate_hz must be in (0, 120] Hz, got {self.rate_hz}")


def _p(values, q: float) -> float:
    return float(np.percentile(list(values), q)) if values else 0.0


def _heartbeat_stopped(bus: Bus, summary: dict) -> None:
    """The last heartbeat: state "stopped", the summary's figures (all but its dicts) as info."""
    bus.heartbeat(
        "stopped", force=True, info={k: v for k, v in summary.items() if not isinstance(v, dict)}
    )


def run(cfg: CamerasConfig, stop: threading.Event | None = None) -> dict:
    """Publish until ``stop`` is set, ``duration_s`` passes or a signal arrives.

    Returns:
        Summary figures (sim: pairs published, pair rate, render/encode and state→publish
        latencies; opencv: frames per side, grab→publish latencies).

    Raises:
        DeviceError: ``camera:opencv`` and a camera cannot be opened (nothing published).
    """
    stop = stop_on_signals(stop)
    if isinstance(cfg.camera, CameraConfig):
        return _run_opencv(cfg, cfg.camera, stop)
    return _run_sim(cfg, cfg.camera, stop)


def _run_opencv(cfg: CamerasConfig, cam_cfg: CameraConfig, stop: threading.Event) -> dict:
    errors: collections.Counter[str] = collections.Counter()
    latency_ms: collections.deque[float] = collections.deque(maxlen=300)  # stamp → published
    with Bus(cfg.bus, cfg.service) as bus:
        pubs = {side: bus.publisher(ROBOT_CAMERA, side=side) for side in cam_cfg.specs()}

        def on_frame(frame: CameraFrame) -> None:  # each camera's own thread
            pubs[frame.side].put(frame)
            latency_ms.append((now_ns() - frame.stamp_ns) * 1e-6)

        try:
            cams = open_cameras(cam_cfg, on_frame)
        except (ConfigError, DeviceError) as err:
            errors[type(err).__name__] += 1
            bus.heartbeat("no device", force=True, last_error=str(err), errors=dict(errors))
            raise
        try:
            t_end = None if cfg.duration_s is None else time.monotonic() + cfg.duration_s
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                why = "; ".join(c.error for c in cams if c.error)
                bus.heartbeat(
                    "no frames" if why else "running",
                    period_s=cfg.heartbeat_period_s,
                    last_error=why,
                    errors=dict(errors),
                    rates_hz={side: p.rate.rate_hz() for side, p in pubs.items()},
                    latencies_ms={
                        "stamp_to_publish_p50": _p(latency_ms, 50),
                        "stamp_to_publish_p99": _p(latency_ms, 99),
                    },
                    info={f"{c.side}_frames": c.frames for c in cams} | {"size_px": cam_cfg.size},
                )
                stop.wait(min(0.05, cfg.heartbeat_period_s))
        finally:
            for cam in cams:
                cam.close()
        summary = {
            **{f"{c.side}_frames": c.frames for c in cams},
            "stamp_to_publish_ms_p50": _p(latency_ms, 50),
            "stamp_to_publish_ms_p99": _p(latency_ms, 99),
            "errors": dict(errors),
        }
        _heartbeat_stopped(bus, summary)
    return summary


def _run_sim(cfg: CamerasConfig, scene_cfg: SceneConfig, stop: threading.Event) -> dict:
    scene = WristCameraScene(scene_cfg)
    size = scene_cfg.size_px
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
                    frames = {
                        side: jpeg_frame(rgb, side, state.stamp_ns, scene_cfg.jpeg_quality)
                        for side, rgb in images.items()
                    }
                    t2 = time.perf_counter()
                    for side in SIDES:
                        pubs[side].put(frames[side])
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
            _heartbeat_stopped(bus, summary)
    finally:
        scene.close()
    return summary
