"""The recorder service: everything under ``bifrost/<robot_id>/`` into mcap files.

One raw Zenoh subscriber on ``bifrost/<robot_id>/**`` feeds a queue; the service's own
loop decodes, writes, flushes, rotates, answers episode commands (see
:mod:`services.recorder.control`) and sends heartbeats.

Receive time is the Zenoh router's timestamp of the sample (the HLC a router stamps on
every sample it forwards, taken in Rust when the sample arrives there); without one (no
router on the path) it is the wall clock in the callback. A Python callback waits for the
GIL behind the writer, and a receive stamp taken there carries that wait; the router's
stamp, taken before the callback, carries none of it.

File layout: ``<out_dir>/<episode>_<part>.mcap``, one channel per Zenoh key (topic = the
key), one schema per message type (see :mod:`services.recorder.schema`), message data =
the payload bytes as received, ``log_time`` = receive time, ``publish_time`` = the
message's ``stamp_ns``, ``sequence`` = its ``seq``. Every part opens with a
``bifrost.episode`` metadata record (episode, part, task, operator, layout, calibration,
notes, seed, software version, robot id, start time) and closes with
``bifrost.episode_end`` (reason, counts, and ``demo_success`` of a scripted demonstration).

Bad payloads (not msgpack, unknown schema, wrong schema for the key, failed validation)
are counted per error class in the heartbeat and — with ``keep_rejected`` (default) —
kept raw on channel ``_rejected/<key>`` (no schema, encoding
``application/octet-stream``, the error class in ``publish_time``-less form: the channel
metadata names the first error) so that nothing seen on the bus is silently lost. They
never stop the recorder. Messages arriving while no episode runs are counted
(``idle_dropped``) and dropped unread: an idle recorder does not decode them, so a backlog
queued on a starved host drains fast and a ``start`` behind it is answered soon. Sequence
gaps (``seq_gaps``) are counted within episodes: each start forgets the last ``seq`` seen.
"""

from __future__ import annotations

import collections
import gc
import json
import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common.bounds import Positive, check_bounds
from common.bus import Bus, BusConfig, ErrorCounter, RateMeter
from common.errors import ConfigError, MessageError
from common.lifecycle import stop_on_signals
from common.messages import decode
from common.topics import prefix, recorder_control_key, topic_for_key
from services.recorder.control import COMMANDS, STOP_WAIT_S
from services.recorder.mcap_file import COMPRESSIONS, McapFile
from services.recorder.recovery import find_unfinished, recover
from services.recorder.schema import REJECTED_PREFIX

__all__ = [
    "EPISODE",
    "EPISODE_END",
    "Recorder",
    "RecorderConfig",
    "episode_end_metadata",
    "episode_metadata",
    "run",
    "software_version",
]

SERVICE = "recorder"
LAYOUTS = ("K5", "K7")
#: Names of the metadata records that open and close every part file.
EPISODE, EPISODE_END = "bifrost.episode", "bifrost.episode_end"


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings.

    Attributes:
        bus: How to reach the bus (robot id, router endpoints).
        out_dir: Directory of the recordings.
        autostart: Start an episode at launch (with ``task``/``operator``/``layout``)
            instead of waiting for a ``start`` command.
        task: Task name of an autostarted episode.
        operator: Operator of an autostarted episode.
        layout: Keypoint layout of an autostarted episode: K5 or K7.
        rotate_size_mb: Start a new part when a file exceeds this size [MiB].
        rotate_duration_s: Start a new part after this long [s].
        flush_period_s: Close the open chunk and hand it to the OS this often [s]; bounds
            what a SIGKILL loses.
        chunk_size_kb: Chunk size bound [KiB].
        compression: Chunk compression: none, zstd or lz4.
        fsync: fsync at every flush as well (power-loss safety; slower).
        keep_rejected: Keep undecodable payloads raw on ``_rejected/<key>`` (else drop them).
        max_queue: Received samples waiting to be written before new ones are dropped.
        shutdown_drain_s: At shutdown, what is queued is written for at most this long [s];
            the rest is counted as ``unwritten`` in the episode's end record, so that the file
            is finalized within the process's exit deadline
            (:data:`common.lifecycle.EXIT_DEADLINE_S`) even with a backlog under load.
        recover_on_start: Finalize ``.mcap.part`` files left by a crash at start-up.
        duration_s: Stop after this long [s] (None: run until SIGINT/SIGTERM).
    """

    bus: BusConfig = field(default_factory=BusConfig)
    out_dir: str = "recordings"
    autostart: bool = False
    task: str = "unnamed"
    operator: str = ""
    layout: str = "K5"
    rotate_size_mb: Positive[float] = 2048.0
    rotate_duration_s: Positive[float] = 600.0
    flush_period_s: Positive[float] = 0.25
    chunk_size_kb: int = 512
    compression: str = "none"
    fsync: bool = False
    keep_rejected: bool = True
    max_queue: int = 200_000
    shutdown_drain_s: float = 1.0
    recover_on_start: bool = True
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(
                f"layout {self.layout!r} is not valid; valid layouts: {', '.join(LAYOUTS)}"
            )
        if self.compression not in COMPRESSIONS:
            raise ConfigError(
                f"compression {self.compression!r} is not valid; valid: {', '.join(COMPRESSIONS)}"
            )
        check_bounds(self)


def software_version() -> str:
    """bifrost's package version and, when run from a git checkout, the commit."""
    try:
        from importlib.metadata import version

        ver = version("bifrost")
    except Exception:
        ver = "0.1.0"
    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=2,
        ).stdout.strip()
        if commit:
            ver += f"+g{commit}"
    except (OSError, subprocess.SubprocessError):
        pass
    return ver


def episode_metadata(
    episode_id: str,
    fields: Mapping[str, Any],
    *,
    operator: str,
    software_version: str,
    robot_id: str,
    started_ns: int,
) -> dict[str, str]:
    """The ``bifrost.episode`` record of an episode (without its ``part``) from the fields
    of a ``start`` command (``task`` and ``layout`` resolved; ``operator`` the default
    when the fields name none)."""
    return {
        "episode": episode_id,
        "task": str(fields["task"]),
        "operator": str(fields.get("operator", operator)),
        "layout": str(fields["layout"]),
        "calibration": json.dumps(fields.get("calibration", {}), sort_keys=True),
        "notes": str(fields.get("notes", "")),
        "seed": str(fields.get("seed", "")),
        "software_version": software_version,
        "robot_id": robot_id,
        "started_ns": str(started_ns),
    }


def episode_end_metadata(
    episode_id: str,
    part: int,
    reason: str,
    *,
    stopped_ns: int,
    messages: int,
    errors: Mapping[str, int],
    seq_gaps: Mapping[str, int],
    unwritten: int,
    demo_success: bool | None,
) -> dict[str, str]:
    """The ``bifrost.episode_end`` record that closes a part file: why it closed, its
    message count, the errors and sequence gaps seen, and the scripted demonstrator's
    success (``"true"``/``"false"``; ``""`` when the episode has none)."""
    return {
        "episode": episode_id,
        "part": str(part),
        "reason": reason,
        "stopped_ns": str(stopped_ns),
        "messages": str(messages),
        "errors": json.dumps(dict(errors), sort_keys=True),
        "seq_gaps": json.dumps(dict(seq_gaps), sort_keys=True),
        "unwritten": str(unwritten),
        "demo_success": "" if demo_success is None else str(bool(demo_success)).lower(),
    }


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")[:40] or "episode"


@dataclass
class _Episode:
    episode_id: str
    meta: dict[str, str]
    part: int = 0
    file: McapFile | None = None
    files: list[str] = field(default_factory=list)
    messages: int = 0


class Recorder:
    """The recorder's state; :func:`run` drives it. Usable in-process (tests, tools)."""

    def __init__(self, cfg: RecorderConfig):
        self.cfg = cfg
        self.out_dir = Path(cfg.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.recovered: list[Path] = []
        if cfg.recover_on_start:
            for part in find_unfinished(self.out_dir):
                self.recovered.append(recover(part))
        self.version = software_version()
        self.errors = ErrorCounter()
        self.received = 0
        self.written = 0
        self.rejected = 0
        self.idle_dropped = 0
        self.overflow = 0
        self.unwritten = 0  # queued at shutdown past ``shutdown_drain_s``
        self.seq_gaps: collections.Counter[str] = collections.Counter()
        self._last_seq: dict[str, tuple[str, int]] = {}
        # A ``stop`` waiting for its sender's last samples: (query, {key: seq}, demo_success,
        # monotonic deadline).
        self._pending_stop: tuple[zenoh.Query, dict[str, int], Any, float] | None = None
        self._rate_in = RateMeter()
        self._rate_out = RateMeter()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._episode: _Episode | None = None
        self._last_flush = time.monotonic()
        self._prefix = prefix(cfg.bus.robot_id) + "/"
        self.bus = Bus(cfg.bus, SERVICE)
        try:
            self._sub = self.bus.session.declare_subscriber(self._prefix + "**", self._on_sample)
            self._queryable = self.bus.session.declare_queryable(
                recorder_control_key(cfg.bus.robot_id), self._on_query
            )
        except Exception:
            self.bus.close()
            raise
        if cfg.autostart:
            self.start_episode({"task": cfg.task, "operator": cfg.operator, "layout": cfg.layout})

    # ------------------------------------------------------------------ Zenoh callbacks
    def _on_sample(self, sample: zenoh.Sample) -> None:
        stamp = sample.timestamp  # the router's arrival time (module docstring)
        t_ns = time.time_ns() if stamp is None else stamp.get_time_as_ntp64().as_nanos()
        if self._queue.qsize() >= self.cfg.max_queue:
            self.overflow += 1
            self.errors.add("QueueOverflow", str(sample.key_expr))
            return
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), t_ns))

    def _on_query(self, query: zenoh.Query) -> None:
        # Commands travel through the data queue so they apply in arrival order.
        self._queue.put((None, query, time.time_ns()))

    # ------------------------------------------------------------------ episodes
    @property
    def recording(self) -> bool:
        return self._episode is not None

    @property
    def current_file(self) -> Path | None:
        ep = self._episode
        return ep.file.part_path if ep is not None and ep.file is not None else None

    def start_episode(self, fields: dict[str, Any]) -> dict:
        if self._episode is not None:
            self.stop_episode("restarted")
        layout = str(fields.get("layout", self.cfg.layout))
        if layout not in LAYOUTS:
            raise ConfigError(
                f"layout {layout!r} is not valid; valid layouts: {', '.join(LAYOUTS)}"
            )
        task = str(fields.get("task", self.cfg.task))
        base = f"{time.strftime('%Y%m%d-%H%M%S')}_{_slug(task)}"
        episode_id, n = base, 1
        while any(self.out_dir.glob(f"{episode_id}_*")):
            n += 1
            episode_id = f"{base}-{n}"
        meta = episode_metadata(
            episode_id,
            {**fields, "task": task, "layout": layout},
            operator=self.cfg.operator,
            software_version=self.version,
            robot_id=self.cfg.bus.robot_id,
            started_ns=time.time_ns(),
        )
        self._episode = _Episode(episode_id, meta)
        self._last_seq.clear()  # a gap across the idle time before this episode is none
        part = self._open_part()
        return {"ok": True, "episode": episode_id, "file": str(part.path)}

    def _open_part(self) -> McapFile:
        """Open the episode's next part file; returns it."""
        ep = self._episode
        assert ep is not None  # called while an episode is recorded
        path = self.out_dir / f"{ep.episode_id}_{ep.part:03d}.mcap"
        ep.file = McapFile(
            path,
            chunk_size=self.cfg.chunk_size_kb * 1024,
            compression=self.cfg.compression,
            fsync=self.cfg.fsync,
        )
        ep.file.metadata(EPISODE, {**ep.meta, "part": str(ep.part)})
        ep.file.flush()
        return ep.file

    def _close_part(self, reason: str, demo_success: bool | None = None) -> None:
        ep = self._episode
        assert ep is not None and ep.file is not None  # an episode has a part open
        f = ep.file
        f.metadata(
            EPISODE_END,
            episode_end_metadata(
                ep.episode_id,
                ep.part,
                reason,
                stopped_ns=time.time_ns(),
                messages=f.messages,
                errors=self.errors.snapshot(),
                seq_gaps=dict(self.seq_gaps),
                unwritten=self.unwritten,
                demo_success=demo_success,
            ),
        )
        ep.files.append(str(f.close()))
        ep.file = None

    def stop_episode(self, reason: str = "stop", demo_success: bool | None = None) -> dict:
        ep = self._episode
        if ep is None:
            return {"ok": False, "error": "no episode is being recorded"}
        self._close_part(reason, demo_success)
        self._episode = None
        return {"ok": True, "episode": ep.episode_id, "files": ep.files, "messages": ep.messages}

    def status(self) -> dict:
        ep = self._episode
        return {
            "ok": True,
            "recording": ep is not None,
            "episode": ep.episode_id if ep else "",
            "file": str(ep.file.path) if ep and ep.file else "",
            "messages": ep.messages if ep else 0,
            "received": self.received,
            "written": self.written,
            "rejected": self.rejected,
            "errors": self.errors.snapshot(),
        }

    # ------------------------------------------------------------------ the loop
    def step(self, timeout_s: float = 0.05) -> int:
        """Process what is queued (waiting up to ``timeout_s`` [s] for the first item)."""
        n = 0
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            item = None
        deadline = time.monotonic() + 0.05
        while item is not None:
            key, payload, t_ns = item
            if key is None:
                self._finish_pending_stop(force=True)  # commands apply in arrival order
                self._handle_query(payload)
            else:
                self._handle_sample(key, payload, t_ns)
            n += 1
            if time.monotonic() > deadline:
                break  # leave time for flushes and heartbeats under load
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                item = None
        self._finish_pending_stop(force=False)
        self._housekeeping()
        return n

    def _handle_sample(self, key: str, payload: bytes, t_ns: int) -> None:
        self.received += 1
        self._rate_in.tick()
        ep = self._episode
        if ep is None:
            self.idle_dropped += 1
            return
        topic = topic_for_key(self.cfg.bus.robot_id, key)
        try:
            msg = decode(payload, topic.msg_type if topic is not None else None)
        except MessageError as err:
            self.rejected += 1
            self.errors.add(err, key)
            if self.cfg.keep_rejected:
                part = self._maybe_rotate(len(payload))
                cid = part.channel(REJECTED_PREFIX + key, "", {"first_error": type(err).__name__})
                part.write(cid, payload, log_time_ns=t_ns, publish_time_ns=t_ns, sequence=0)
                ep.messages += 1
            return
        self._track_seq(key, msg.source, msg.seq)
        part = self._maybe_rotate(len(payload))
        cid = part.channel(key, msg.SCHEMA, {"source": msg.source})
        part.write(cid, payload, log_time_ns=t_ns, publish_time_ns=msg.stamp_ns, sequence=msg.seq)
        ep.messages += 1
        self.written += 1
        self._rate_out.tick()

    def _track_seq(self, key: str, source: str, seq: int) -> None:
        last = self._last_seq.get(key)
        if last is not None and last[0] == source and seq > last[1] + 1:
            self.seq_gaps[key] += seq - last[1] - 1
        self._last_seq[key] = (source, seq)

    def _handle_query(self, query: zenoh.Query) -> None:
        try:
            try:
                raw = query.payload.to_string() if query.payload is not None else "{}"
                request = json.loads(raw or "{}")
                if not isinstance(request, dict):
                    raise ValueError("the payload must be a JSON object")
            except ValueError as err:
                answer = {
                    "ok": False,
                    "error": f"bad command payload ({err}); send JSON like "
                    '{"cmd": "start", "task": "pick"}',
                }
            else:
                cmd = request.pop("cmd", None)
                if cmd == "start":
                    answer = self.start_episode(request)
                elif cmd == "stop":
                    wanted = request.get("last_seq") or {}
                    if not isinstance(wanted, dict):
                        raise ValueError("last_seq must be a JSON object {key: seq}")
                    self._pending_stop = (
                        query,
                        {str(k): int(v) for k, v in wanted.items()},
                        request.get("demo_success"),
                        time.monotonic() + STOP_WAIT_S,
                    )
                    self._finish_pending_stop(force=False)
                    return
                elif cmd == "status":
                    answer = self.status()
                else:
                    answer = {
                        "ok": False,
                        "error": f"command {cmd!r} does not exist; valid commands: "
                        f"{', '.join(COMMANDS)}",
                    }
        except Exception as err:  # a command must never kill the recorder
            self.errors.add(err, "command")
            answer = {"ok": False, "error": f"{type(err).__name__}: {err}"}
        self._reply(query, answer)

    def _finish_pending_stop(self, force: bool) -> None:
        """Stop the episode of a pending ``stop`` once every ``last_seq`` it names has been
        received, its wait is over, or ``force`` (another command came, or shutdown)."""
        if self._pending_stop is None:
            return
        query, wanted, demo_success, deadline = self._pending_stop
        seen = {k: v[1] for k, v in self._last_seq.items()}
        missing = {k: seq - seen.get(k, 0) for k, seq in wanted.items() if seen.get(k, 0) < seq}
        if missing and not force and time.monotonic() < deadline:
            return
        self._pending_stop = None
        answer = self.stop_episode(demo_success=demo_success)
        if answer["ok"] and missing:
            answer["not_received"] = missing
        self._reply(query, answer)

    def _reply(self, query: zenoh.Query, answer: dict) -> None:
        try:
            query.reply(recorder_control_key(self.cfg.bus.robot_id), json.dumps(answer))
        except zenoh.ZError as err:
            self.errors.add(err, "command reply")
        finally:
            query.drop()

    def _maybe_rotate(self, incoming_bytes: int = 0) -> McapFile:
        """Start the next part when the open one is full or old; returns the open part."""
        ep = self._episode
        assert ep is not None and ep.file is not None  # an episode has a part open
        f = ep.file
        if f.messages and (
            f.data_bytes + incoming_bytes > self.cfg.rotate_size_mb * 2**20
            or f.age_s() > self.cfg.rotate_duration_s
        ):
            self._close_part("rotation")
            ep.part += 1
            return self._open_part()
        return f

    def _housekeeping(self) -> None:
        ep = self._episode
        now = time.monotonic()
        if ep is not None and ep.file is not None:
            self._maybe_rotate()
            if now - self._last_flush >= self.cfg.flush_period_s:
                ep.file.flush()
                self._last_flush = now
        ep = self._episode
        self.bus.heartbeat(
            "recording" if ep is not None else "idle",
            rates_hz={"received": self._rate_in.rate_hz(), "written": self._rate_out.rate_hz()},
            errors=self.errors.snapshot(),
            last_error=self.errors.last,
            info={
                "episode": ep.episode_id if ep else "",
                "file": str(ep.file.path) if ep and ep.file else "",
                "messages": ep.messages if ep else 0,
                "queue": self._queue.qsize(),
                "received": self.received,
                "written": self.written,
                "rejected": self.rejected,
                "idle_dropped": self.idle_dropped,
                "overflow": self.overflow,
                "seq_gaps": int(sum(self.seq_gaps.values())),
            },
        )

    def close(self) -> None:
        """Write what is queued (for at most ``shutdown_drain_s``; the rest is counted in
        ``unwritten``), finalize the open episode, leave the bus."""
        try:
            self._sub.undeclare()
            self._queryable.undeclare()
        except zenoh.ZError:
            pass
        deadline = time.monotonic() + self.cfg.shutdown_drain_s
        while not self._queue.empty() and time.monotonic() < deadline:
            self.step(0.0)
        self.unwritten = self._queue.qsize()
        self._finish_pending_stop(force=True)
        if self._episode is not None:
            self.stop_episode("shutdown")
        self.bus.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run(cfg: RecorderConfig, stop: threading.Event | None = None) -> dict:
    """Run the recorder until ``stop`` is set, SIGINT/SIGTERM, or ``cfg.duration_s``; returns its
    status."""
    stop = stop_on_signals(stop)
    t_end = None if cfg.duration_s is None else time.monotonic() + cfg.duration_s
    # Receive stamps are taken in Zenoh's callback thread, which waits for the GIL while the
    # main loop writes: a 0.5 ms switch interval (Python's default is 5 ms) bounds that wait,
    # and freezing the start-up objects keeps collector pauses short.
    sys.setswitchinterval(0.0005)
    with Recorder(cfg) as rec:
        gc.freeze()
        for path in rec.recovered:
            print(f"recorder: recovered {path}", flush=True)
        print(
            f"recorder: listening on {rec._prefix}** ; control at"
            f" {recorder_control_key(cfg.bus.robot_id)}; files in {rec.out_dir}",
            flush=True,
        )
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            rec.step(0.05)
        status = rec.status()
    return status
