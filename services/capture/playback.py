"""Playing a scripted motion onto the bus: one message per tick, absolute deadlines."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from common.bus import Bus, BusConfig
from common.messages import Message
from common.realtime import Ticker
from common.topics import Topic

__all__ = ["play"]


def play(
    bus_cfg: BusConfig,
    service: str,
    topic: Topic,
    message_at: Callable[[float], Message | None],
    duration_s: float,
    rate_hz: float,
    motion: str,
    stop: threading.Event | None = None,
) -> int:
    """Publish ``message_at(t)`` on ``topic`` as ``service`` every 1/``rate_hz`` [s].

    t [s] runs from 0 at the start; the play ends once t passes ``duration_s`` or ``stop``
    is set. Each tick also beats the heartbeat (state ``running``, the topic's rate, the
    ``motion`` name and t), also on ticks where ``message_at`` returns None (nothing sent).

    Returns:
        The number of messages published.
    """
    stop = stop or threading.Event()
    n = 0
    with Bus(bus_cfg, service) as bus:
        pub = bus.publisher(topic)
        ticker = Ticker(1.0 / rate_hz)
        t0 = time.perf_counter()
        while not stop.is_set():
            t = time.perf_counter() - t0
            if t > duration_s:
                break
            msg = message_at(t)
            if msg is not None:
                pub.put(msg)
                n += 1
            bus.heartbeat(
                "running",
                rates_hz={topic.name: pub.rate.rate_hz()},
                info={"motion": motion, "t": t},
            )
            ticker.wait(stop)
    return n
