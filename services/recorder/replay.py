"""Replay a recording onto the bus with its original timing.

``python -m services.recorder.replay FILE [--speed 2] [--loop] [--keys 'bifrost/g1/capture/**']
[--start-offset-s 10] [--rt-priority 50] [--control [--force]]``, or :func:`replay` from Python.

Payloads go out byte for byte as recorded (``seq``, ``source`` and ``stamp_ns`` included),
on their original keys, in receive-time (``log_time``) order; message i leaves at
``t0 + (log_time_i − log_time_first) / speed`` on an absolute deadline, so errors do not
accumulate. Rejected payloads (``_rejected/…``) are never replayed.

A replay never drives a robot by default. Only the topics of :data:`REPLAYED_BY_DEFAULT`
go out: the capture streams (keypoints, grippers, wrist cameras) and the recorded q_low,
which is what a live retarget/controller would consume as a new demonstration. Every
other key (references, robot state, joint commands, action chunks, robot cameras, safety
commands, heartbeats, keys outside the topic table) is a *control* stream: a replayed
heartbeat impersonates a live service, a replayed command or state fights the live
controller. ``control=True`` adds them, and only onto a robot id other than the recorded
one (``bus.robot_id`` + ``remap_robot_id``), unless ``force=True`` as well (the robot
bridge's command guard still rejects replayed commands: they are stale and foreign).
``keys`` narrows the selection further (intersection). What was left out is counted per
topic in :attr:`ReplayResult.skipped_by_topic`.

Stamps are the recorded ones, so a live retarget's gate drops replayed keypoints older
than its ``max_age_s`` and the bridge's gripper guard drops stale widths. ``restamp=True``
replays the capture streams as a new live demonstration instead: every message's
``stamp_ns`` is shifted by one offset per pass, the pass's start (wall clock) minus the
recording's first ``log_time``, so that at ``speed`` 1 each message arrives as old as it
was when it was recorded; then they pass the same gate, SKR, controller and guards as an
operator's. Not with ``control``: a re-stamped command would pass for a fresh one.

Fidelity (record → replay → record gives the same messages, timing within a few ms):

- **QoS.** By default (``qos="lossless"``) every key is published reliable with
  ``BLOCK`` congestion control, keeping the topic table's priority and express flag.
  The table's control QoS (best effort, drop on congestion) is right for a live
  controller but lets a replay silently lose references when the machine is busy;
  ``qos="topic"`` restores the table's QoS exactly.
- **One thread.** The sender reads the file itself, in the slack before each deadline
  (``lookahead_s`` ahead), so no reader thread of the replay holds the GIL when a
  deadline comes (the ``replay`` CLI process has no other Python thread at all): a reader
  thread would make the sender wait for the GIL behind it, and for the OS to schedule it.
- **Order.** Messages are sent in ``log_time`` order (stable, so each key keeps its
  order): the file holds them in the recorder's arrival order, which the bus's
  priorities reorder by up to a millisecond.
- **Warm start.** The first ``lookahead_s`` is read and its publishers are declared
  before the clock starts, so the first messages are not late by a declaration; the
  session creates Zenoh's shared-memory pool when it opens (``bus.shared_memory``
  ``init`` unless set), not at the first camera frame, whose ``put`` it would stall.
- **No collector pauses.** The garbage collector is frozen and off while replaying (the
  send loop makes no reference cycles); a full collection of a process that imported
  numpy, Zenoh and tyro would stall the sender.
- **Priority.** ``rt_priority`` runs the process under SCHED_FIFO (needs root or
  CAP_SYS_NICE), as the controller does; on a loaded machine that is what keeps the
  sender's wake-ups on time.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import heapq
import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
import zenoh
from tqdm import tqdm

from common.bus import Bus, BusConfig, RateMeter
from common.errors import ConfigError, MessageError
from common.messages import decode, encode
from common.realtime import set_rt_priority, sleep_until
from common.topics import (
    GRIPPER,
    KEYPOINTS,
    LOWER_BODY,
    RECORDING,
    WRIST_CAMERA,
    QoS,
    Topic,
    prefix,
    topic_for_key,
)
from services.recorder.reader import Recording, iter_recording
from services.recorder.schema import REJECTED_PREFIX

__all__ = ["REPLAYED_BY_DEFAULT", "ReplayConfig", "ReplayResult", "replay"]

#: Topics a replay publishes without ``control``: the capture and recording streams; every
#: other key (the rest of :data:`~common.topics.TOPICS` and keys outside it) needs ``control``.
REPLAYED_BY_DEFAULT: tuple[Topic, ...] = (KEYPOINTS, GRIPPER, WRIST_CAMERA, LOWER_BODY)

_SETTLE_S = 0.1
_READ_MARGIN_S = 0.003  # stop reading this long before a deadline (one read step is <= ~1.5 ms)
_REORDER_S = 0.05  # before a message is sent, the file is read at least this far past it


@dataclass(frozen=True)
class ReplayConfig:
    """Replay settings. By default only capture streams (keypoints, grippers, wrist cameras)
    and q_low are replayed; control streams need ``--control`` and another robot id, or ``--force``.

    Attributes:
        file: The mcap recording to replay.
        bus: How to reach the bus; ``bus.robot_id`` is the prefix replayed onto.
        speed: Time scale: 2 plays twice as fast, 0.5 half as fast.
        loop: Start over at the end, until stopped (or ``max_passes``).
        max_passes: With ``loop``, stop after this many passes (0: until stopped).
        keys: Zenoh key expressions (recorded keys, e.g. ``bifrost/g1/capture/**``); only
            matching keys of the selected topics are replayed; empty: all selected topics.
        start_offset_s: Skip this much of the recording's beginning [s].
        control: Also replay the control streams (reference, robot state, joint command,
            action chunk, robot camera, safety, heartbeats, keys outside the topic table);
            only onto another robot id (``bus.robot_id`` with ``remap_robot_id``) unless ``force``.
        force: With ``control``, allow replaying control streams onto the robot id they
            were recorded under, i.e. onto a live robot's keys.
        remap_robot_id: Replay keys recorded under another robot id onto ``bus.robot_id``.
        restamp: Shift the stamps to the replay's clock (module docstring): the capture
            streams replayed as a new live demonstration. Not with ``control``.
        qos: ``lossless``: reliable + blocking on every key (topic priority and express
            kept); ``topic``: the topic table's QoS as live publishers use it.
        rt_priority: SCHED_FIFO priority of the replay process (1-99; 0 leaves the
            default scheduler). Needs CAP_SYS_NICE/root; without it a warning is printed.
        lookahead_s: Recording time read ahead of the sender [s] (bounds memory).
        send_log: Write each send's due, start and end times (wall clock [ns], comparable
            with ``log_time``) and payload size to this ``.npz`` (diagnosis of timing).
        progress: Show a tqdm progress bar.
        json: Print the result as one JSON line (``__main__`` only).
    """

    file: tyro.conf.Positional[str]
    bus: BusConfig = field(default_factory=BusConfig)
    speed: float = 1.0
    loop: bool = False
    max_passes: int = 0
    keys: tuple[str, ...] = ()
    start_offset_s: float = 0.0
    control: bool = False
    force: bool = False
    remap_robot_id: bool = False
    restamp: bool = False
    qos: Literal["lossless", "topic"] = "lossless"
    rt_priority: int = 0
    lookahead_s: float = 1.0
    send_log: str = ""
    progress: bool = True
    json: bool = False

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ConfigError(f"speed must be positive, got {self.speed}")
        if self.start_offset_s < 0:
            raise ConfigError(f"start_offset_s must be non-negative, got {self.start_offset_s}")
        if self.qos not in ("lossless", "topic"):
            raise ConfigError(f"qos {self.qos!r} is not valid; valid: lossless, topic")
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError(f"rt_priority must be in 0..99, got {self.rt_priority}")
        if self.max_passes < 0:
            raise ConfigError(f"max_passes must be non-negative, got {self.max_passes}")
        if not self.lookahead_s >= _REORDER_S:
            raise ConfigError(
                f"lookahead_s must be at least {_REORDER_S} s, got {self.lookahead_s}"
            )
        if not os.path.isfile(self.file):
            raise ConfigError(f"recording {self.file!r} does not exist")
        if self.force and not self.control:
            raise ConfigError("force only applies with control (--control --force)")
        if self.restamp and self.control:
            raise ConfigError(
                "restamp applies to the capture streams only; control streams keep their"
                " recorded stamps (a re-stamped command would pass for a fresh one)"
            )


@dataclass
class ReplayResult:
    """What a replay did: messages sent, passes, how late sends started (``put`` − due) [ms], and
    the longest single ``put`` [ms] (long puts mean back-pressure from the bus, not a late wake-up).
    ``duration_s`` is playback time: first pass's clock start to the last send [s].
    ``skipped_by_topic`` counts the messages left out by reason: a topic name (or
    ``other`` for keys outside the table) for the control streams not selected,
    ``keys`` for the ``keys`` filter, ``start_offset``, ``rejected``, and with ``restamp``
    ``undecodable``."""

    published: int = 0
    passes: int = 0
    skipped: int = 0
    skipped_by_topic: dict[str, int] = field(default_factory=dict)
    late_ms_max: float = 0.0
    late_ms_mean: float = 0.0
    late_ms_p99: float = 0.0
    put_ms_max: float = 0.0
    duration_s: float = 0.0
    qos: str = "lossless"
    rt_priority: int = 0


def _recorded_topic(key: str) -> Topic | None:
    """The table's topic of a recorded key, whatever robot id it was recorded under."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "bifrost":
        return None
    try:
        return topic_for_key(parts[1], key)
    except ConfigError:  # not a valid robot id chunk: not a bifrost key
        return None


def _skip_reason(cfg: ReplayConfig, key: str, filters: list[zenoh.KeyExpr]) -> str | None:
    """Why a recorded key is not replayed (None: it is)."""
    if key.startswith(REJECTED_PREFIX) or key.startswith("?"):
        return "rejected"
    topic = _recorded_topic(key)
    if topic not in REPLAYED_BY_DEFAULT and not cfg.control:
        return topic.name if topic is not None else "other"
    if filters and not any(f.intersects(zenoh.KeyExpr(key)) for f in filters):
        return "keys"
    return None


def _check_control_target(cfg: ReplayConfig) -> None:
    """With ``control``, refuse to replay control streams onto their recorded robot id unless
    forced.

    Raises:
        ConfigError: the file holds control keys, selected by ``keys``, that would land on their
            own robot id.
    """
    if not cfg.control or cfg.force:
        return
    from mcap.reader import make_reader

    with open(cfg.file, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None:  # an unfinalized file: no channel table; take the keys from the messages
        keys = {m.topic for m in iter_recording(Recording(path=Path(cfg.file)))}
    else:
        keys = {ch.topic for ch in summary.channels.values()}
    filters = [zenoh.KeyExpr(k) for k in cfg.keys]
    landing = sorted(
        k
        for k in keys
        if _skip_reason(cfg, k, filters) is None
        and _target_key(cfg, k) == k
        and _recorded_topic(k) not in REPLAYED_BY_DEFAULT
    )
    if landing:
        raise ConfigError(
            f"--control would replay {len(landing)} control key(s) onto the robot they were"
            f" recorded from (e.g. {landing[0]}), where a live controller and robot bridge may run."
            " Replay them onto another robot id (--bus.robot-id OTHER --remap-robot-id), leave out"
            " --control (capture and q_low only), or add --force to send them anyway (the robot"
            " bridge's guard rejects stale, foreign commands)"
        )


def _target_key(cfg: ReplayConfig, topic: str) -> str:
    if not cfg.remap_robot_id:
        return topic
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != "bifrost":
        return topic
    return f"{prefix(cfg.bus.robot_id)}/{parts[2]}"


def _qos(cfg: ReplayConfig, key: str) -> QoS:
    topic = topic_for_key(cfg.bus.robot_id, key)
    qos = topic.qos if topic is not None else RECORDING
    if cfg.qos == "topic":
        return qos
    return QoS(qos.priority, zenoh.CongestionControl.BLOCK, qos.express, zenoh.Reliability.RELIABLE)


def _message_count(path: str) -> int | None:
    """Messages in a finalized file (from its summary); None when it has none."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        return summary.statistics.message_count if summary and summary.statistics else None
    except Exception:  # truncated or unrecovered file: no summary, no total
        return None


class _Pass:
    """One pass of the file in send order, read by the sender itself between deadlines.

    A heap of (offset_s, file index, publisher, payload, topic) holds what is read and not
    yet sent; the file index keeps the sort stable, so each key keeps its order. Once
    ``shift_ns`` is set (``restamp``), :meth:`pop` re-stamps each payload by it.
    """

    def __init__(self, cfg: ReplayConfig, session: zenoh.Session, pubs: dict[str, zenoh.Publisher]):
        self.cfg, self.session, self.pubs = cfg, session, pubs
        self._filters = [zenoh.KeyExpr(k) for k in cfg.keys]
        self._messages = iter_recording(Recording(path=Path(cfg.file)))
        self._heap: list[tuple[float, int, zenoh.Publisher, bytes, Topic | None]] = []
        self._first_ns: int | None = None
        self._read = 0
        self.read_s = float("-inf")  # offset of the latest message read
        self.ended = False
        self.skipped: collections.Counter[str] = collections.Counter()
        self.shift_ns: int | None = None

    def _read_one(self) -> None:
        msg = next(self._messages, None)
        if msg is None:
            self.ended = True
            return
        if self._first_ns is None:
            self._first_ns = msg.log_time_ns
        offset_s = (msg.log_time_ns - self._first_ns) * 1e-9
        reason = (
            "start_offset"
            if offset_s < self.cfg.start_offset_s
            else _skip_reason(self.cfg, msg.topic, self._filters)
        )
        if reason is not None:
            self.skipped[reason] += 1
            return
        key = _target_key(self.cfg, msg.topic)
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, **_qos(self.cfg, key).publisher_kwargs()
            )
        offset_s -= self.cfg.start_offset_s
        self._read += 1
        heapq.heappush(
            self._heap, (offset_s, self._read, pub, msg.data, _recorded_topic(msg.topic))
        )
        self.read_s = max(self.read_s, offset_s)

    def read_ahead(self, ahead_s: float, until: float = float("inf")) -> None:
        """Read until ``ahead_s`` past the next message is in (or the file ended), but stop at
        ``until`` (``time.perf_counter``)."""
        while not self.ended and (not self._heap or self.read_s < self._heap[0][0] + ahead_s):
            if time.perf_counter() >= until:
                return
            self._read_one()

    def start(self, t0_wall_ns: int) -> None:
        """With ``restamp``: the pass's clock starts at ``t0_wall_ns`` (wall clock [ns])."""
        if self.cfg.restamp and self._first_ns is not None:
            self.shift_ns = t0_wall_ns - self._first_ns - int(self.cfg.start_offset_s * 1e9)

    def pop(self) -> tuple[float, zenoh.Publisher, bytes] | None:
        """The next message to send (None at the end); reads on if the file is not read
        ``_REORDER_S`` past it, so nothing earlier is still in the file. Re-stamped once
        ``shift_ns`` is set; a payload that does not decode then is skipped (``undecodable``)."""
        while True:
            self.read_ahead(_REORDER_S)
            if not self._heap:
                return None
            offset_s, _, pub, data, topic = heapq.heappop(self._heap)
            if self.shift_ns is None or topic is None:
                return offset_s, pub, data
            try:
                msg = decode(data, topic.msg_type)
            except MessageError:
                self.skipped["undecodable"] += 1
                continue
            return (
                offset_s,
                pub,
                encode(dataclasses.replace(msg, stamp_ns=msg.stamp_ns + self.shift_ns)),
            )


def _save_send_log(path: str, sends: list[tuple[float, float, float, int]]) -> None:
    wall_minus_perf_ns = time.time_ns() - time.perf_counter_ns()
    arr = np.asarray(sends, dtype=np.float64).reshape(-1, 4)
    as_wall = (arr[:, :3] * 1e9).astype(np.int64) + wall_minus_perf_ns
    np.savez(
        path,
        due_ns=as_wall[:, 0],
        put_start_ns=as_wall[:, 1],
        put_end_ns=as_wall[:, 2],
        size_bytes=arr[:, 3].astype(np.int64),
        wall_minus_perf_counter_ns=wall_minus_perf_ns,
    )


def replay(cfg: ReplayConfig, stop: threading.Event | None = None) -> ReplayResult:
    """Publish the recording's messages with their original timing; returns figures."""
    stop = stop or threading.Event()
    _check_control_target(cfg)
    skipped: collections.Counter[str] = collections.Counter()
    result = ReplayResult(qos=cfg.qos, rt_priority=cfg.rt_priority)
    late: list[float] = []
    sends: list[
        tuple[float, float, float, int]
    ] = []  # (due, put start, put end, bytes) with send_log
    late_max = put_max = 0.0
    rate = RateMeter()
    total = _message_count(cfg.file)
    set_rt_priority(cfg.rt_priority, "replay")
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()  # what exists now is never scanned again
    gc.disable()  # no collector pauses on the send path; the loop makes no reference cycles
    t_start: float | None = None  # the first pass's clock start: duration_s is playback time
    t_end = 0.0
    try:
        bus_cfg = dataclasses.replace(cfg.bus, shared_memory=cfg.bus.shared_memory or "init")
        with Bus(bus_cfg, "replay") as bus:
            pubs: dict[str, zenoh.Publisher] = {}
            while not stop.is_set():
                source = _Pass(cfg, bus.session, pubs)
                source.read_ahead(cfg.lookahead_s)
                if result.passes == 0:
                    time.sleep(_SETTLE_S)  # let the new publishers' declarations reach the router
                bar = tqdm(
                    desc=f"replay {os.path.basename(cfg.file)} pass {result.passes + 1}",
                    unit="msg",
                    total=total,
                    disable=not cfg.progress,
                    mininterval=0.5,
                )
                t0 = time.perf_counter()
                source.start(time.time_ns())
                t_start = t0 if t_start is None else t_start
                sent = 0
                next_beat = 0.0
                while not stop.is_set():
                    item = source.pop()
                    if item is None:
                        break
                    offset_s, pub, data = item
                    due = t0 + offset_s / cfg.speed
                    source.read_ahead(cfg.lookahead_s, until=due - _READ_MARGIN_S)
                    if (
                        due >= next_beat
                    ):  # the heartbeat's arguments cost; build them twice a second
                        next_beat = due + 0.5
                        bus.heartbeat(
                            "replaying",
                            rates_hz={"published": rate.rate_hz()},
                            latencies_ms={"late_max": late_max},
                            info={
                                "file": cfg.file,
                                "pass": result.passes + 1,
                                "published": result.published + sent,
                            },
                        )
                    delay = due - time.perf_counter()
                    if delay > 0.25 and stop.wait(
                        delay - 0.05
                    ):  # long pause in the recording: stay stoppable
                        break
                    sleep_until(due)
                    t_put = time.perf_counter()
                    pub.put(data)
                    t_end = time.perf_counter()
                    put_max = max(put_max, t_end - t_put)
                    late_ms = (t_put - due) * 1e3
                    late_max = max(late_max, late_ms)
                    if len(late) < 2_000_000:
                        late.append(late_ms)
                        if cfg.send_log:
                            sends.append((due, t_put, t_end, len(data)))
                    sent += 1
                    rate.tick()
                    bar.update(1)
                stop_pass = stop.is_set()
                bar.update(source.skipped.total())
                bar.close()
                result.published += sent
                skipped.update(source.skipped)
                result.passes += 1
                if stop_pass or not cfg.loop or sent == 0 or result.passes == cfg.max_passes:
                    break
            for pub in pubs.values():
                pub.undeclare()
    finally:
        gc.unfreeze()
        if gc_was_enabled:
            gc.enable()
    if cfg.send_log:
        _save_send_log(cfg.send_log, sends)
    if late:
        arr = np.maximum(np.asarray(late), 0.0)
        result.late_ms_max = float(arr.max())
        result.late_ms_mean = float(arr.mean())
        result.late_ms_p99 = float(np.percentile(arr, 99))
    result.skipped = skipped.total()
    result.skipped_by_topic = dict(sorted(skipped.items()))
    result.put_ms_max = put_max * 1e3
    result.duration_s = max(0.0, t_end - t_start) if t_start is not None else 0.0
    return result


if __name__ == "__main__":
    try:
        cfg = tyro.cli(ReplayConfig)
        out = replay(cfg)
    except ConfigError as err:
        raise SystemExit(f"replay: {err}") from None
    if cfg.json:
        print(json.dumps(dataclasses.asdict(out)), flush=True)
    else:
        left_out = ", ".join(f"{k}={v}" for k, v in out.skipped_by_topic.items()) or "none"
        print(
            f"replayed {out.published} messages in {out.passes} pass(es), {out.duration_s:.1f} s;"
            f" late p99 {out.late_ms_p99:.2f} ms, max {out.late_ms_max:.2f} ms; skipped"
            f" {out.skipped}"
            f" ({left_out}){'' if cfg.control else '; control streams need --control'}",
            flush=True,
        )
