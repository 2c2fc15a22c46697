"""Replay a recording onto the bus with its original timing.

``python -m services.recorder.replay FILE [--speed 2] [--loop] [--keys 'bifrost/g1/capture/**']
[--start-offset-s 10]``, or :func:`replay` from Python.

Payloads go out byte for byte as recorded (``seq``, ``source`` and ``stamp_ns`` included),
on their original keys with the QoS of the topic table; message i leaves at
``t0 + (log_time_i − log_time_first) / speed`` on an absolute deadline, so errors do not
accumulate. Rejected payloads (``_rejected/…``) are never replayed; heartbeats only on
request (a replayed heartbeat would impersonate a live service).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro
import zenoh
from tqdm import tqdm

from common.bus import Bus, BusConfig, RateMeter
from common.errors import ConfigError
from common.topics import RECORDING, prefix, topic_for_key
from services.recorder.reader import Recording, iter_recording
from services.recorder.schema import REJECTED_PREFIX

__all__ = ["ReplayConfig", "ReplayResult", "replay"]


@dataclass(frozen=True)
class ReplayConfig:
    """Replay settings.

    Attributes:
        file: The mcap recording to replay.
        bus: How to reach the bus; ``bus.robot_id`` is the prefix replayed onto.
        speed: Time scale: 2 plays twice as fast, 0.5 half as fast.
        loop: Start over at the end, until stopped.
        keys: Zenoh key expressions to replay (e.g. ``bifrost/g1/capture/**``); empty: all.
        start_offset_s: Skip this much of the recording's beginning [s].
        heartbeats: Replay recorded heartbeats too.
        remap_robot_id: Replay keys recorded under another robot id onto ``bus.robot_id``.
        progress: Show a tqdm progress bar.
    """

    file: tyro.conf.Positional[str]
    bus: BusConfig = field(default_factory=BusConfig)
    speed: float = 1.0
    loop: bool = False
    keys: tuple[str, ...] = ()
    start_offset_s: float = 0.0
    heartbeats: bool = False
    remap_robot_id: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ConfigError(f"speed must be positive, got {self.speed}")
        if self.start_offset_s < 0:
            raise ConfigError(f"start_offset_s must be non-negative, got {self.start_offset_s}")
        if not os.path.isfile(self.file):
            raise ConfigError(f"recording {self.file!r} does not exist")


@dataclass
class ReplayResult:
    """What a replay did: messages sent, passes, and how late sends were [ms]."""

    published: int = 0
    passes: int = 0
    skipped: int = 0
    late_ms_max: float = 0.0
    late_ms_mean: float = 0.0
    duration_s: float = 0.0


def _selected(cfg: ReplayConfig, topic: str, filters: list[zenoh.KeyExpr]) -> bool:
    if topic.startswith(REJECTED_PREFIX) or topic.startswith("?"):
        return False
    if not cfg.heartbeats and "/heartbeat/" in topic:
        return False
    return not filters or any(f.intersects(zenoh.KeyExpr(topic)) for f in filters)


def _target_key(cfg: ReplayConfig, topic: str) -> str:
    if not cfg.remap_robot_id:
        return topic
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != "bifrost":
        return topic
    return f"{prefix(cfg.bus.robot_id)}/{parts[2]}"


def replay(cfg: ReplayConfig, stop: threading.Event | None = None) -> ReplayResult:
    """Publish the recording's messages with their original timing; returns figures."""
    stop = stop or threading.Event()
    filters = [zenoh.KeyExpr(k) for k in cfg.keys]
    result = ReplayResult()
    late_sum = 0.0
    rate = RateMeter()
    t_start = time.monotonic()
    with Bus(cfg.bus, "replay") as bus:
        pubs: dict[str, zenoh.Publisher] = {}
        while not stop.is_set():
            rec = Recording(path=Path(cfg.file))
            bar = tqdm(desc=f"replay {os.path.basename(cfg.file)} pass {result.passes + 1}", unit="msg",
                       disable=not cfg.progress, mininterval=0.5)
            first_ns: int | None = None
            t0 = 0.0
            for msg in iter_recording(rec):
                if stop.is_set():
                    break
                if first_ns is None:
                    first_ns = msg.log_time_ns
                offset_s = (msg.log_time_ns - first_ns) * 1e-9
                if offset_s < cfg.start_offset_s or not _selected(cfg, msg.topic, filters):
                    result.skipped += 1
                    continue
                key = _target_key(cfg, msg.topic)
                pub = pubs.get(key)
                if pub is None:
                    topic = topic_for_key(cfg.bus.robot_id, key)
                    qos = topic.qos if topic is not None else RECORDING
                    pub = pubs[key] = bus.session.declare_publisher(key, **qos.publisher_kwargs())
                if t0 == 0.0:
                    t0 = time.monotonic() - (offset_s - cfg.start_offset_s) / cfg.speed
                due = t0 + (offset_s - cfg.start_offset_s) / cfg.speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pub.put(msg.data)
                late_ms = max(0.0, (time.monotonic() - due) * 1e3)
                late_sum += late_ms
                result.late_ms_max = max(result.late_ms_max, late_ms)
                result.published += 1
                rate.tick()
                bar.update(1)
                bus.heartbeat("replaying", rates_hz={"published": rate.rate_hz()},
                              latencies_ms={"late_max": result.late_ms_max},
                              info={"file": cfg.file, "pass": result.passes + 1, "published": result.published})
            bar.close()
            result.passes += 1
            if not cfg.loop or first_ns is None:
                break
        for pub in pubs.values():
            pub.undeclare()
    result.late_ms_mean = late_sum / result.published if result.published else 0.0
    result.duration_s = time.monotonic() - t_start
    return result


if __name__ == "__main__":
    out = replay(tyro.cli(ReplayConfig))
    print(f"replayed {out.published} messages in {out.passes} pass(es), {out.duration_s:.1f} s; "
          f"late max {out.late_ms_max:.2f} ms, mean {out.late_ms_mean:.3f} ms")
