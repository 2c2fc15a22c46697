"""Zenoh sessions, typed publishers and subscribers, liveliness and heartbeats.

A service opens one :class:`Bus` (a Zenoh session plus a liveliness token
``bifrost/<robot_id>/alive/<service>``), makes typed publishers and subscribers from
the topic table, and calls :meth:`Bus.heartbeat` from its own main loop.

Staleness is part of the contract: :meth:`Subscriber.latest` takes a max age and raises
:class:`~common.errors.StaleError` rather than hand back old data. Age is measured from
when this process *received* the sample (a monotonic clock), so clock offsets between
hosts cannot make fresh data look stale or stale data fresh; the message's own
``stamp_ns`` remains what latency figures use.

Decode failures never escape a Zenoh callback: they are counted per error class in
:attr:`Bus.errors` (and the subscriber's own counter) and the sample is dropped.

Shutdown: zenoh-python runs each Python callback in a thread of its own (a non-daemon
``threading.Thread`` named ``pyo3-closure``) fed by a 256-sample channel, and that thread
drains whatever is still queued after the subscriber is undeclared and the session
closed; the interpreter waits for it at exit. :meth:`Bus.close` therefore first marks
every subscriber closing (a queued sample is then dropped at once, never handed to the
callback), undeclares them, and waits a bounded time for the callback in flight to
return, before it closes the session.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

import zenoh

from common.errors import ConfigError, MessageError, StaleError
from common.messages import Heartbeat, Message, decode, encode, now_ns
from common.topics import HEARTBEAT, Topic, alive_key

__all__ = [
    "Bus",
    "BusConfig",
    "Publisher",
    "RateMeter",
    "Subscriber",
    "open_session",
    "zenoh_config",
]

M = TypeVar("M", bound=Message)
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class BusConfig:
    """How a service reaches the bus.

    Attributes:
        robot_id: The ``<robot_id>`` of every key.
        mode: Zenoh mode: ``client`` (services, the default), ``peer`` or ``router``.
        connect: Endpoints to connect to (the router next to the robot).
        listen: Endpoints to listen on (the router's).
        config_file: A Zenoh JSON5 profile from ``deploy/zenoh/``; ``mode``, ``connect``
            and ``listen`` given here override it when non-empty.
        lease_ms: Transport lease; a cut link is noticed after about this long.
        drop_wait_us: How long a drop-on-congestion sample may wait for a full transmit
            queue before it is dropped [µs] (the publisher's ``put`` blocks that long at
            most). Zenoh's 1 ms default drops control samples on a loaded 2-core host
            whenever its transmit task is descheduled for a millisecond; 5 ms is a quarter
            of a control tick.
        realtime_queue_batches: Transmit queue length of the real-time priority in batches
            (Zenoh default 2, maximum 16). Express control samples are one batch each, so
            the default drops the third sample published while the transmit task is
            starved of CPU; 16 absorbs such bursts without delaying anything when idle.
        shared_memory: Zenoh's shared-memory transport for payloads over 3 KiB to
            sessions on this host: ``lazy`` (Zenoh's default: its 16 MiB pool is created
            and mlocked at the first large ``put``, which stalls that put),
            ``init`` (at session open instead), ``off``; None keeps the profile's setting.
    """

    robot_id: str = "g1"
    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lease_ms: int | None = 1000
    drop_wait_us: int | None = 5000
    realtime_queue_batches: int | None = 16
    shared_memory: str | None = None


_SHARED_MEMORY = ("lazy", "init", "off")


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """A Zenoh config: the profile file if any, then explicit endpoints, multicast off."""
    if cfg.mode not in ("client", "peer", "router"):
        raise ConfigError(f"bus mode {cfg.mode!r} is not valid; valid modes: client, peer, router")
    if cfg.shared_memory is not None and cfg.shared_memory not in _SHARED_MEMORY:
        raise ConfigError(
            f"shared_memory {cfg.shared_memory!r} is not valid; valid: {', '.join(_SHARED_MEMORY)}"
        )
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise ConfigError(
                f"Zenoh profile {path} does not exist; profiles live in deploy/zenoh/"
            )
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(cfg.lease_ms)))
    if cfg.drop_wait_us is not None:
        conf.insert_json5(
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            str(int(cfg.drop_wait_us)),
        )
    if cfg.realtime_queue_batches is not None:
        conf.insert_json5(
            "transport/link/tx/queue/size/real_time", str(int(cfg.realtime_queue_batches))
        )
    if cfg.shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory != "off"))
        if cfg.shared_memory != "off":
            conf.insert_json5("transport/shared_memory/mode", json.dumps(cfg.shared_memory))
    return conf


def open_session(cfg: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as err:
        raise ConfigError(
            f"cannot open a Zenoh {cfg.mode} session (connect={list(cfg.connect)},"
            f" listen={list(cfg.listen)}): {err}; is the router running (`python -m"
            " common.router`)?"
        ) from None


class RateMeter:
    """Events per second over a sliding window of ``window_s`` [s]."""

    def __init__(self, window_s: float = 2.0):
        self._window_s = window_s
        self._times: collections.deque[float] = collections.deque()
        self._lock = threading.Lock()

    def tick(self, t: float | None = None) -> None:
        with self._lock:
            self._times.append(time.monotonic() if t is None else t)

    def rate_hz(self) -> float:
        now = time.monotonic()
        with self._lock:
            while self._times and now - self._times[0] > self._window_s:
                self._times.popleft()
            return len(self._times) / self._window_s


class ErrorCounter:
    """Thread-safe counters by error class name, and the last error text."""

    def __init__(self) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self.last = ""
        self._lock = threading.Lock()

    def add(self, err: Exception | str, context: str = "") -> None:
        name = err if isinstance(err, str) else type(err).__name__
        with self._lock:
            self.counts[name] += 1
            self.last = f"{context}: {err}" if context else str(err)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


class Publisher(Generic[M]):
    """Typed publisher of one topic; stamps ``seq`` and ``source`` on the wire."""

    def __init__(self, session: zenoh.Session, topic: Topic[M], key: str, source: str):
        self.topic = topic
        self.key = key
        self._source = source
        self._pub = session.declare_publisher(key, **topic.qos.publisher_kwargs())
        self.seq = 0
        self.rate = RateMeter()

    def put(self, msg: M) -> bytes:
        """Publish a message; returns the exact payload bytes sent."""
        if not isinstance(msg, self.topic.msg_type):
            raise ConfigError(
                f"topic {self.topic.name!r} carries {self.topic.msg_type.__name__}, "
                f"not {type(msg).__name__}"
            )
        self.seq += 1
        payload = encode(msg, seq=self.seq, source=self._source)
        self._pub.put(payload)
        self.rate.tick()
        return payload

    def close(self) -> None:
        self._pub.undeclare()


@dataclass
class _Slot(Generic[M]):
    msg: M | None = None
    received: float = 0.0  # monotonic [s]
    queue: collections.deque = field(default_factory=collections.deque)


class Subscriber(Generic[M]):
    """Typed subscriber. Control topics keep only the newest sample; others queue.

    Args:
        callback: Called from Zenoh's thread with each valid message (optional).
        maxlen: Queue bound for queued subscribers (oldest dropped, counted).
        newest_only: Keep only the newest sample (no queue); None takes the topic's own
            setting. A reader of a recording topic that only wants the latest (a viewer,
            the policy's images) passes True.
    """

    def __init__(
        self,
        session: zenoh.Session,
        topic: Topic[M],
        key: str,
        errors: ErrorCounter,
        callback: Callable[[M], None] | None = None,
        maxlen: int = 10_000,
        newest_only: bool | None = None,
    ):
        self.topic = topic
        self.key = key
        self.newest_only = topic.newest_only if newest_only is None else newest_only
        self.errors = ErrorCounter()
        self._bus_errors = errors
        self._callback = callback
        self._slot: _Slot[M] = _Slot(queue=collections.deque())
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self.received = 0
        self.rate = RateMeter()
        self._closing = False
        self._thread: threading.Thread | None = None  # Zenoh's callback thread, once seen
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._closing:
            return
        if self._thread is None:
            self._thread = threading.current_thread()
        try:
            msg = decode(sample.payload.to_bytes(), self.topic.msg_type)
        except MessageError as err:
            self.errors.add(err, self.topic.name)
            self._bus_errors.add(err, self.topic.name)
            return
        now = time.monotonic()
        with self._cond:
            self._slot.msg, self._slot.received = msg, now
            if not self.newest_only:
                if len(self._slot.queue) == self._maxlen:
                    self.errors.add("QueueOverflow", self.topic.name)
                    self._bus_errors.add("QueueOverflow", self.topic.name)
                    self._slot.queue.popleft()
                self._slot.queue.append(msg)
            self.received += 1
            self._cond.notify_all()
        self.rate.tick(now)
        if self._callback is not None:
            try:
                self._callback(msg)
            except Exception as err:  # a faulty callback must not kill Zenoh's thread
                self._bus_errors.add(err, f"{self.topic.name} callback")

    def latest(self, max_age_s: float) -> M:
        """The newest message, if it arrived less than ``max_age_s`` [s] ago.

        Raises:
            StaleError: nothing received yet, or the newest sample is too old.
        """
        with self._cond:
            msg, received = self._slot.msg, self._slot.received
        if msg is None:
            raise StaleError(self.topic.name, float("inf"), max_age_s)
        age = time.monotonic() - received
        if age > max_age_s:
            raise StaleError(self.topic.name, age, max_age_s)
        return msg

    def age_s(self) -> float:
        """Seconds since the newest sample arrived (inf if none)."""
        with self._cond:
            return (
                float("inf") if self._slot.msg is None else time.monotonic() - self._slot.received
            )

    def wait(self, timeout_s: float) -> bool:
        """Block until there is something to read or ``timeout_s`` [s] passes.

        Queued topics: until the queue is non-empty. Newest-only topics: until a sample
        arrives after this call. Returns whether one did.
        """
        with self._cond:
            n = self.received
            if self.newest_only:
                return self._cond.wait_for(lambda: self.received > n, timeout=timeout_s)
            return self._cond.wait_for(lambda: bool(self._slot.queue), timeout=timeout_s)

    def drain(self) -> list[M]:
        """All queued messages in arrival order (queued topics only)."""
        with self._cond:
            out = list(self._slot.queue)
            self._slot.queue.clear()
        return out

    def quiesce(self) -> None:
        """From now on samples are dropped on arrival; the callback is not called again."""
        self._closing = True

    def close(self, timeout_s: float = 1.0) -> bool:
        """Quiesce, undeclare, and wait up to ``timeout_s`` [s] for the callback in flight.

        Returns whether Zenoh's callback thread has ended (True if it never ran).
        """
        self.quiesce()
        self._sub.undeclare()
        thread = self._thread
        if thread is None or thread is threading.current_thread():
            return True
        thread.join(timeout_s)
        return not thread.is_alive()


class Bus:
    """A service's connection to the bus: session, liveliness token, heartbeat.

    Use as a context manager; closing quiesces the callbacks, then undeclares everything
    and closes the session (see the module docstring).
    """

    def __init__(self, cfg: BusConfig, service: str):
        self.cfg = cfg
        self.service = service
        self.session = open_session(cfg)
        self.errors = ErrorCounter()
        self._token = self.session.liveliness().declare_token(alive_key(cfg.robot_id, service))
        self._heartbeat = Publisher(
            self.session, HEARTBEAT, HEARTBEAT.key(cfg.robot_id, service=service), service
        )
        self._started = time.monotonic()
        self._last_beat = 0.0
        self._closeables: list[Publisher | Subscriber] = []
        self._closed = False

    def key(self, topic: Topic, **fields: str) -> str:
        return topic.key(self.cfg.robot_id, **fields)

    def publisher(self, topic: Topic[M], **fields: str) -> Publisher[M]:
        pub = Publisher(self.session, topic, self.key(topic, **fields), self.service)
        self._closeables.append(pub)
        return pub

    def subscriber(
        self,
        topic: Topic[M],
        callback: Callable[[M], None] | None = None,
        maxlen: int = 10_000,
        newest_only: bool | None = None,
        **fields: str,
    ) -> Subscriber[M]:
        sub = Subscriber(
            self.session,
            topic,
            self.key(topic, **fields),
            self.errors,
            callback,
            maxlen,
            newest_only,
        )
        self._closeables.append(sub)
        return sub

    def heartbeat_due(self, period_s: float = 0.5) -> bool:
        """Whether :meth:`heartbeat` with this ``period_s`` [s] would publish now; a fast loop
        builds its heartbeat fields only then."""
        return time.monotonic() - self._last_beat >= period_s

    def heartbeat(
        self, state: str = "running", *, period_s: float = 0.5, force: bool = False, **kwargs
    ) -> bool:
        """Publish a heartbeat if ``period_s`` [s] passed since the last; call it from the main
        loop.

        Keyword arguments are :class:`~common.messages.Heartbeat` fields (rates_hz,
        latencies_ms, info, ...); bus decode errors are merged into ``errors``.
        Returns whether one was sent.
        """
        now = time.monotonic()
        if not force and now - self._last_beat < period_s:
            return False
        self._last_beat = now
        errors = self.errors.snapshot()
        errors.update(kwargs.pop("errors", {}))
        last_error = kwargs.pop("last_error", "") or self.errors.last
        self._heartbeat.put(
            Heartbeat(
                stamp_ns=now_ns(),
                service=self.service,
                state=state,
                pid=os.getpid(),
                uptime_s=now - self._started,
                errors=errors,
                last_error=last_error,
                **kwargs,
            )
        )
        return True

    def close(self, timeout_s: float = 1.0) -> None:
        """Quiesce every callback, undeclare everything, close the session; idempotent.

        Waits at most ``timeout_s`` [s] in all for callbacks in flight. A callback still
        running then, or a session close that Zenoh times out (router unreachable), is
        reported on stderr; the session is closed either way.
        """
        if self._closed:
            return
        self._closed = True
        subscribers = [item for item in self._closeables if isinstance(item, Subscriber)]
        for sub in subscribers:
            sub.quiesce()
        deadline = time.monotonic() + timeout_s
        stuck = []
        for sub in subscribers:
            try:
                if not sub.close(max(0.0, deadline - time.monotonic())):
                    stuck.append(sub.topic.name)
            except zenoh.ZError:
                pass
        if stuck:
            print(
                f"{self.service}: callbacks of {', '.join(stuck)} still running {timeout_s:.1f} s"
                " into close",
                file=sys.stderr,
                flush=True,
            )
        for item in self._closeables:
            if isinstance(item, Publisher):
                try:
                    item.close()
                except zenoh.ZError:
                    pass
        self._closeables.clear()
        try:
            self._token.undeclare()
        except zenoh.ZError:
            pass
        try:
            self.session.close()
        except zenoh.ZError as err:
            print(f"{self.service}: closing the Zenoh session: {err}", file=sys.stderr, flush=True)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
