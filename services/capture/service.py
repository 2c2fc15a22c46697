"""The capture service: sources → keypoint, gripper and wrist-image topics.

``python -m services.capture source:sim`` (the default) runs the scripted demonstrator,
``python -m services.capture source:task --source.task pick_place --source.seed 3`` one
physical demonstration of a task instance (one recorder episode: the service starts it
before the first message and stops it with the demonstrator's success, then exits),
``python -m services.capture source:rig`` the real rig (PICO, grippers, wrist cameras).
The loop runs at ``rate_hz`` (90, the keypoint rate) on absolute deadlines, polls every
source, publishes what they produced and sends the heartbeat (rates per stream, source
states, rejected-sample counters).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Annotated

import tyro

from common.bus import Bus, BusConfig, Publisher
from common.errors import BifrostError, ConfigError
from common.lifecycle import stop_on_signals
from common.messages import now_ns
from common.realtime import Ticker
from common.recording import recorder_command
from services.capture.camera import CameraConfig
from services.capture.gripper import GripperConfig
from services.capture.pico import PicoConfig
from services.capture.sim import SimConfig
from services.capture.source import Source, make_source
from services.capture.task import TaskConfig

__all__ = ["CaptureConfig", "RigConfig", "SourceConfig", "check_devices", "run"]

SERVICE = "capture"


@dataclass(frozen=True)
class RigConfig:
    """The real rig: the PICO headset and body trackers, the gripper encoders, the wrist
    cameras (three sources).

    Attributes:
        pico: Settings of the ``pico`` source (keypoints).
        gripper: Settings of the ``gripper`` source (gripper widths).
        camera: Settings of the ``camera`` source (wrist images).
    """

    pico: PicoConfig = field(default_factory=PicoConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


#: What captures: a subcommand per rig (``source:sim``, the scripted demonstrator with
#: rendered wrist cameras; ``source:task``, its physical demonstration of one task
#: instance; ``source:rig``, the real devices), each with its settings.
SourceConfig = (
    Annotated[SimConfig, tyro.conf.subcommand("sim")]
    | Annotated[TaskConfig, tyro.conf.subcommand("task")]
    | Annotated[RigConfig, tyro.conf.subcommand("rig")]
)


@tyro.conf.configure(tyro.conf.CascadeSubcommandArgs)
@dataclass(frozen=True)
class CaptureConfig:
    """Capture settings.

    Attributes:
        bus: How to reach the bus.
        source: What captures, with its settings: ``source:sim``, ``source:task`` or
            ``source:rig``.
        rate_hz: Loop (keypoint) rate [Hz].
        duration_s: Stop after this long [s] (None: until SIGINT/SIGTERM).
        dry_run: Only list the devices the sources would open, opening and releasing each,
            and exit 1 if any is missing (:func:`check_devices`); no bus, nothing published.
    """

    bus: BusConfig = field(default_factory=BusConfig)
    source: SourceConfig = field(default_factory=SimConfig)
    rate_hz: float = 90.0
    duration_s: float | None = None
    dry_run: bool = False

    def __post_init__(self) -> None:
        if self.rate_hz <= 0:
            raise ConfigError("rate_hz must be positive")

    @property
    def sources(
        self,
    ) -> tuple[SimConfig | TaskConfig | PicoConfig | GripperConfig | CameraConfig, ...]:
        """The config of each source that runs: the sim, the task, or the rig's three devices."""
        src = self.source
        return (src.pico, src.gripper, src.camera) if isinstance(src, RigConfig) else (src,)


def check_devices(cfg: CaptureConfig) -> bool:
    """Print each device the sources would open and whether it opened; True if all did."""
    print("capture --dry-run: the devices it would open", flush=True)
    ok = True
    for c in cfg.sources:
        try:
            found = make_source(c).probe()
        except BifrostError as err:  # a config that builds no source
            found = [(type(c).__name__, f"{type(err).__name__}: {err}")]
        for device, status in found:
            ok &= status == "ok"
            print(f"  {device}: {'ok' if status == 'ok' else 'MISSING: ' + status}", flush=True)
    return ok


def run(cfg: CaptureConfig, stop: threading.Event | None = None) -> dict[str, int]:
    """Run until ``stop``, a signal, ``duration_s``, or the end of a source's episode;
    returns the messages published per key.

    Raises:
        RecorderCommandError: a source's episode could not be started (no recorder).
    """
    stop = stop_on_signals(stop)
    sources: list[Source] = [make_source(c) for c in cfg.sources]
    with Bus(cfg.bus, SERVICE) as bus:
        pubs: dict[tuple, Publisher] = {}
        for src in sources:
            try:
                src.connect()
            except BifrostError as err:
                src.count_error(err)
                bus.heartbeat("no device", force=True, last_error=str(err))
                for s in sources:
                    s.disconnect()
                raise
        print(
            f"capture: {', '.join(s.name for s in sources)} at {cfg.rate_hz:g} Hz "
            f"on bifrost/{cfg.bus.robot_id}/capture/",
            flush=True,
        )
        episodes = [s for s in sources if s.episode() is not None]
        for src in episodes:
            try:
                fields = src.episode() or {}
                recorder_command(bus.session, cfg.bus.robot_id, "start", **fields)
            except BifrostError:
                for s in sources:
                    s.disconnect()
                raise
        t_start = time.monotonic()
        # Late ticks count as overruns; far behind, the deadline skips ahead (no burst).
        ticker = Ticker(1.0 / cfg.rate_hz, max_lag_s=0.1, spin_s=0.0)
        try:
            while not stop.is_set():
                if cfg.duration_s is not None and time.monotonic() - t_start >= cfg.duration_s:
                    break
                now = now_ns()
                for src in sources:
                    try:
                        emissions = src.poll(now)
                    except BifrostError as err:
                        src.count_error(err)
                        continue
                    for em in emissions:
                        key = (em.topic.name, tuple(sorted(em.fields.items())))
                        pub = pubs.get(key)
                        if pub is None:
                            pub = pubs[key] = bus.publisher(em.topic, **em.fields)
                        pub.put(em.msg)
                outcomes = [s.outcome() for s in episodes]
                if episodes and all(o is not None for o in outcomes):
                    last_seq = {p.key: p.seq for p in pubs.values()}
                    for o in outcomes:
                        recorder_command(
                            bus.session, cfg.bus.robot_id, "stop", last_seq=last_seq, **(o or {})
                        )
                    break
                if bus.heartbeat_due():  # the sources' figures only when a beat goes out
                    states = {s.name: s.state for s in sources}
                    errors: dict[str, int] = {}
                    info: dict = {"overruns": ticker.late}
                    for s in sources:
                        for k, v in s.errors.items():
                            errors[k] = errors.get(k, 0) + v
                        info.update({f"{s.name}.{k}": v for k, v in s.info().items()})
                        info[f"{s.name}.state"] = s.state
                    bus.heartbeat(
                        "running"
                        if all(v == "running" for v in states.values())
                        else next(v for v in states.values() if v != "running"),
                        rates_hz={
                            p.key.rsplit("/capture/", 1)[-1]: p.rate.rate_hz()
                            for p in pubs.values()
                        },
                        errors=errors,
                        info=info,
                        last_error=next((s.last_error for s in sources if s.last_error), ""),
                    )
                ticker.wait(stop)
        finally:
            for s in sources:
                s.disconnect()
        return {p.key: p.seq for p in pubs.values()}
