"""What the bus says about every service: liveliness, heartbeats, observed key rates.

The monitor holds one Zenoh session (a :class:`~common.bus.Bus`, so the status service
has its own token and heartbeat), a liveliness subscriber with history on
``bifrost/<robot_id>/alive/*`` and one subscriber on ``bifrost/<robot_id>/**`` that
counts samples per key, decodes heartbeats and reads the ``source`` and ``seq`` from the
header of every message on a key that has one publisher (:data:`ONE_PUBLISHER_TOPICS`).
Supervisor state, when a supervisord socket is configured, is read on request over its
XML-RPC interface.

The robot is ok only if every service is and none of these holds (each is named in
``why`` of the ``robot`` section and of the service it concerns):

- the controller's heartbeat state (its safety mode) is ``hold`` or ``damping``
  (``ramp`` is fine and noted);
- an e-stop is latched (``info.estop`` of the robot bridge or of the controller);
- the robot bridge damps on its own (``info.damping`` without ``info.estop``) or its
  standby drives (``info.standby``);
- the robot bridge's guard rejected commands within ``guard_window_s`` (the rise of
  ``info.guard_rejected`` and of the ``errors["guard_<reason>"]`` counters);
- a control key (or the keypoint key, which retarget turns into references frame by
  frame) has a second publisher: within ``publisher_window_s``, more than one
  ``source``, or one source whose ``seq`` drops back more than once (two senders that
  share a name interleave their counters; a restart drops back once).

All ages are measured on this host's monotonic clock from when a sample *arrived*, so
clock offsets between hosts never make a service look fresh or stale.
"""

from __future__ import annotations

import collections
import threading
import time
import xmlrpc.client
from dataclasses import dataclass, field
from typing import Any, cast

import msgpack
import zenoh

from common.bus import Bus, RateMeter
from common.errors import DecodeError, MessageError
from common.messages import Heartbeat, decode
from common.topics import (
    ACTION_CHUNK,
    GRIPPER_COMMAND,
    HEARTBEAT,
    JOINT_COMMAND,
    KEYPOINTS,
    REFERENCE,
    ROBOT_STATE,
    Topic,
    prefix,
    topic_for_key,
)
from services.status.config import StatusConfig

__all__ = ["ONE_PUBLISHER_TOPICS", "Monitor", "SenderRecord", "ServiceRecord", "SupervisorClient"]

#: Keys with one legitimate publisher each; a second one fights it for the robot (a second
#: keypoint stream, a replay's say, interleaves old and new references out of retarget).
ONE_PUBLISHER_TOPICS: tuple[Topic, ...] = (
    KEYPOINTS,
    REFERENCE,
    GRIPPER_COMMAND,
    ROBOT_STATE,
    JOINT_COMMAND,
    ACTION_CHUNK,
)
_UNSAFE_MODES = ("hold", "damping")  # controller safety modes in which the robot is not ok
_GUARD_PREFIX = "guard_"  # the robot bridge's rejection counters: errors["guard_<reason>"]
_MAX_SOURCES = 64  # per key; a flood of made-up sources cannot grow the monitor


@dataclass
class ServiceRecord:
    """Everything seen of one service (mutable, guarded by the monitor's lock)."""

    name: str
    alive: bool | None = None  # None: no token seen yet
    alive_changed: float = 0.0  # monotonic [s]
    heartbeat: Heartbeat | None = None
    heartbeat_received: float = 0.0  # monotonic [s]
    heartbeats: int = 0
    pids: list[int] = field(default_factory=list)  # distinct pids seen, in order (restarts)
    decode_errors: int = 0


@dataclass
class SenderRecord:
    """Who sent on one control key lately: (arrival [s], source) and seq drop-backs."""

    key: str
    seen: collections.deque = field(default_factory=collections.deque)  # (monotonic [s], source)
    drops: collections.deque = field(default_factory=collections.deque)  # (monotonic [s], source)
    last_seq: dict[str, int] = field(default_factory=dict)
    decode_errors: int = 0

    def add(self, now: float, source: str, seq: int, window_s: float) -> None:
        self.seen.append((now, source))
        last = self.last_seq.get(source)
        if last is not None and seq <= last:
            self.drops.append((now, source))
        self.last_seq[source] = seq
        self.trim(now, window_s)

    def trim(self, now: float, window_s: float) -> None:
        for dq in (self.seen, self.drops):
            while dq and now - dq[0][0] > window_s:
                dq.popleft()
        if len(self.last_seq) > _MAX_SOURCES:
            recent = {src for _, src in self.seen}
            self.last_seq = {k: v for k, v in self.last_seq.items() if k in recent}

    def describe(self, now: float, window_s: float) -> dict[str, Any]:
        """Sources in the window and, when there is one, why this is a second publisher."""
        self.trim(now, window_s)
        sources = collections.Counter(src for _, src in self.seen)
        drops = collections.Counter(src for _, src in self.drops)
        why = ""
        if len(sources) > 1:
            why = (
                f"second publisher on {self.key}: sources "
                + ", ".join(f"{src!r} ({n})" for src, n in sorted(sources.items()))
                + f" in the last {window_s:g} s"
            )
        elif any(n > 1 for n in drops.values()):
            src, n = drops.most_common(1)[0]
            why = (
                f"second publisher on {self.key}: source {src!r} sends interleaved seq "
                f"({n} drops back in the last {window_s:g} s)"
            )
        return {
            "sources": dict(sorted(sources.items())),
            "seq_drops": dict(drops),
            "decode_errors": self.decode_errors,
            "second_publisher": bool(why),
            "why": why,
        }


@dataclass
class GuardHistory:
    """The robot bridge's guard counters over time, to tell a recent rise from old totals."""

    entries: collections.deque = field(
        default_factory=collections.deque
    )  # (monotonic [s], {name: count})

    def add(self, now: float, counts: dict[str, int], window_s: float) -> None:
        self.entries.append((now, counts))
        while len(self.entries) > 1 and now - self.entries[1][0] >= window_s:
            self.entries.popleft()

    def rise(self, now: float, window_s: float) -> dict[str, int]:
        """Counter increase since the newest entry at least ``window_s`` old (else the oldest)."""
        if not self.entries:
            return {}
        base = self.entries[0][1]
        for t, counts in self.entries:
            if now - t >= window_s:
                base = counts
        latest = self.entries[-1][1]
        return {k: v - base.get(k, 0) for k, v in latest.items() if v - base.get(k, 0) > 0}


def _sender(payload: bytes) -> tuple[str, int]:
    """``(source, seq)`` from a message's wire header; the fields are not validated (consumers do
    that), which keeps this far cheaper than a full decode of a robot state.

    Raises:
        DecodeError: not msgpack, not a map, or no string ``source`` and integer ``seq``.
    """
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"payload is not msgpack: {type(err).__name__}") from None
    if (
        not isinstance(body, dict)
        or not isinstance(body.get("source"), str)
        or not isinstance(body.get("seq"), int)
    ):
        raise DecodeError("payload is not a message: no string source and integer seq")
    return body["source"], body["seq"]


def _guard_counts(beat: Heartbeat) -> dict[str, int]:
    """``rejected`` (total) and one count per reason (``stale``, ``foreign``...) from a bridge
    heartbeat."""
    counts = {
        name[len(_GUARD_PREFIX) :]: int(n)
        for name, n in beat.errors.items()
        if name.startswith(_GUARD_PREFIX) and isinstance(n, (int, float))
    }
    total = beat.info.get("guard_rejected")
    counts["rejected"] = int(total) if isinstance(total, (int, float)) else sum(counts.values())
    return counts


@dataclass
class KeyRecord:
    key: str
    count: int = 0
    bytes: int = 0
    received: float = 0.0  # monotonic [s]
    rate: RateMeter = field(default_factory=RateMeter)


class SupervisorClient:
    """Reads process states from supervisord's XML-RPC interface (unix socket or http)."""

    def __init__(self, url: str, timeout_s: float = 1.0):
        from supervisor.xmlrpc import SupervisorTransport

        self.url = url
        transport = SupervisorTransport(None, None, url)
        # NB: SupervisorTransport never reads a timeout attribute (supervisor 4.3.0).
        transport.timeout = timeout_s  # pyright: ignore[reportAttributeAccessIssue]
        self._proxy = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=transport)
        self._lock = threading.Lock()

    def processes(self) -> dict[str, dict[str, Any]]:
        """Program name → {state, pid, description, ...}; raises OSError when unreachable."""
        with self._lock:
            infos = cast(list[dict], self._proxy.supervisor.getAllProcessInfo())  # XML-RPC
        return {
            info["name"]: {
                "state": info["statename"],
                "pid": info["pid"],
                "description": info["description"],
                "spawnerr": info.get("spawnerr", ""),
                "exitstatus": info.get("exitstatus", 0),
            }
            for info in infos
        }


class Monitor:
    """Bus-side state of the status service; thread-safe snapshots for the HTTP side."""

    def __init__(self, cfg: StatusConfig):
        self.cfg = cfg
        self._prefix = prefix(cfg.bus.robot_id)
        self._lock = threading.Lock()
        self._services: dict[str, ServiceRecord] = {
            name: ServiceRecord(name) for name in cfg.expected
        }
        self._keys: dict[str, KeyRecord] = {}
        self._senders: dict[str, SenderRecord] = {}
        self._guard = GuardHistory()
        self._inputs: dict[str, tuple[str, ...]] = {}
        for item in cfg.inputs:
            service, _, topic = item.partition(":")
            self._inputs[service] = self._inputs.get(service, ()) + (topic,)
        self.supervisor = SupervisorClient(cfg.supervisor_url) if cfg.supervisor_url else None
        self.bus = Bus(cfg.bus, cfg.name)
        self._started = time.monotonic()
        session = self.bus.session
        self._data_sub = session.declare_subscriber(f"{self._prefix}/**", self._on_sample)
        self._alive_sub = session.liveliness().declare_subscriber(
            f"{self._prefix}/alive/*", self._on_alive, history=True
        )

    # ------------------------------------------------------------------ Zenoh callbacks

    def _record(self, name: str) -> ServiceRecord:
        rec = self._services.get(name)
        if rec is None:
            rec = self._services[name] = ServiceRecord(name)
        return rec

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            rec = self._record(name)
            rec.alive = sample.kind == zenoh.SampleKind.PUT
            rec.alive_changed = time.monotonic()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        now = time.monotonic()
        payload = sample.payload.to_bytes()
        with self._lock:
            rec = self._keys.get(key)
            if rec is None:
                rec = self._keys[key] = KeyRecord(key)
            rec.count += 1
            rec.bytes += len(payload)
            rec.received = now
        rec.rate.tick(now)
        topic = topic_for_key(self.cfg.bus.robot_id, key)
        if topic in ONE_PUBLISHER_TOPICS:
            self._on_control(key, payload, now)
            return
        if topic is not HEARTBEAT:
            return
        service = key.rsplit("/", 1)[-1]
        try:
            beat = decode(payload, Heartbeat)
        except MessageError as err:
            self.bus.errors.add(err, f"heartbeat of {service}")
            with self._lock:
                self._record(service).decode_errors += 1
            return
        with self._lock:
            srv = self._record(service)
            srv.heartbeat, srv.heartbeat_received = beat, now
            srv.heartbeats += 1
            if beat.pid and (not srv.pids or srv.pids[-1] != beat.pid):
                srv.pids.append(beat.pid)
                if (
                    service == self.cfg.robot_service and len(srv.pids) > 1
                ):  # a restarted bridge counts from 0
                    self._guard.entries.clear()
                    self._guard.add(now, {}, self.cfg.guard_window_s)
            if service == self.cfg.robot_service:
                self._guard.add(now, _guard_counts(beat), self.cfg.guard_window_s)

    def _on_control(self, key: str, payload: bytes, now: float) -> None:
        try:
            source, seq = _sender(payload)
        except DecodeError as err:  # garbage on a control key: counted; its consumers reject it too
            self.bus.errors.add(err, key)
            with self._lock:
                self._senders.setdefault(key, SenderRecord(key)).decode_errors += 1
            return
        with self._lock:
            self._senders.setdefault(key, SenderRecord(key)).add(
                now, source, seq, self.cfg.publisher_window_s
            )

    # ------------------------------------------------------------------ snapshots

    def topics(self) -> dict[str, dict[str, Any]]:
        """Observed keys: topic name, rate [Hz], age of the newest sample [s], counts."""
        now = time.monotonic()
        with self._lock:
            keys = list(self._keys.values())
        out = {}
        for rec in sorted(keys, key=lambda r: r.key):
            topic = topic_for_key(self.cfg.bus.robot_id, rec.key)
            out[rec.key] = {
                "topic": topic.name if topic else None,
                "rate_hz": round(rec.rate.rate_hz(), 2),
                "age_s": round(now - rec.received, 3),
                "count": rec.count,
                "bytes": rec.bytes,
                "stale": now - rec.received > self.cfg.topic_stale_after_s,
            }
        return out

    def _topic_age(self, topic_name: str, now: float) -> float:
        """Age [s] of the newest sample of any key of a topic (inf if never seen); lock held."""
        ages = [
            now - rec.received
            for rec in self._keys.values()
            if (t := topic_for_key(self.cfg.bus.robot_id, rec.key)) is not None
            and t.name == topic_name
        ]
        return min(ages) if ages else float("inf")

    def supervisor_state(self) -> tuple[dict[str, dict[str, Any]] | None, str]:
        if self.supervisor is None:
            return None, ""
        try:
            return self.supervisor.processes(), ""
        except (OSError, xmlrpc.client.Error) as err:
            return None, f"supervisor at {self.cfg.supervisor_url} unreachable: {err}"

    def status(self) -> dict[str, Any]:
        """The whole document: ``ok`` (every service and the robot), ``robot``, ``services``."""
        procs, sup_error = self.supervisor_state()
        now = time.monotonic()
        with self._lock:
            robot, by_service = self._robot(now)
            names = set(self._services) | set(procs or ())
            services = {
                name: self._describe(name, procs, sup_error, now, by_service.get(name, []))
                for name in sorted(names)
            }
        return {
            "ok": robot["ok"] and all(s["ok"] for s in services.values()),
            "robot": robot,
            "services": services,
        }

    def services(self) -> dict[str, dict[str, Any]]:
        """Every known service (expected, seen on the bus or run by supervisord)."""
        return self.status()["services"]

    def _robot(self, now: float) -> tuple[dict[str, Any], dict[str, list[str]]]:
        """The robot section and the reasons that concern each service; lock held."""
        cfg = self.cfg
        bridge = (
            self._services.get(cfg.robot_service) or ServiceRecord(cfg.robot_service)
        ).heartbeat
        ctrl = (
            self._services.get(cfg.controller_service) or ServiceRecord(cfg.controller_service)
        ).heartbeat
        by_service: dict[str, list[str]] = collections.defaultdict(list)
        notes: list[str] = []
        mode = ctrl.state if ctrl is not None else None
        if mode in _UNSAFE_MODES:
            by_service[cfg.controller_service].append(f"controller in {mode}")
        elif mode == "ramp":
            notes.append("controller ramping in")
        estop_by = [
            who
            for who, beat in (("robot bridge", bridge), ("controller", ctrl))
            if beat is not None and beat.info.get("estop") is True
        ]
        if estop_by:
            reason = f"e-stop latched ({', '.join(estop_by)}); `bifrost rearm` clears it"
            for who in estop_by:
                by_service[
                    cfg.robot_service if who == "robot bridge" else cfg.controller_service
                ].append(reason)
        info = bridge.info if bridge is not None else {}
        if (
            info.get("damping") is True and info.get("estop") is not True
        ):  # an e-stop's damping is said above
            by_service[cfg.robot_service].append(
                "robot bridge damping on its own (standby failed or robot falling)"
            )
        if info.get("standby") is True:
            by_service[cfg.robot_service].append(
                "controller commands stopped; standby holding the robot"
            )
        totals = _guard_counts(bridge) if bridge is not None else {}
        recent = self._guard.rise(now, cfg.guard_window_s)
        recent_n = recent.pop("rejected", 0) or sum(recent.values())
        if recent_n:
            detail = ", ".join(f"{k}={v}" for k, v in sorted(recent.items()))
            by_service[cfg.robot_service].append(
                f"robot bridge rejected {recent_n} commands in the last "
                f"{cfg.guard_window_s:g} s" + (f": {detail}" if detail else "")
            )
        keys = {
            key: rec.describe(now, cfg.publisher_window_s)
            for key, rec in sorted(self._senders.items())
        }
        conflicts = [k["why"] for k in keys.values() if k["second_publisher"]]
        for key, k in keys.items():
            topic = topic_for_key(cfg.bus.robot_id, key)
            for service, inputs in self._inputs.items():
                if k["second_publisher"] and topic is not None and topic.name in inputs:
                    by_service[service].append(k["why"])
        why: list[str] = []
        for reason in [r for rs in by_service.values() for r in rs] + conflicts:
            if reason not in why:
                why.append(reason)
        robot = {
            "ok": not why,
            "why": why,
            "notes": notes,
            "controller_state": mode,
            "estop": bool(estop_by),
            "estop_by": estop_by,
            "standby": info.get("standby") is True,
            "damping": info.get("damping") is True,
            "command_source": info.get("command_source", ""),
            "guard": {
                "rejected": totals.get("rejected", 0),
                "by_reason": {k: v for k, v in totals.items() if k != "rejected"},
                "recent_rejected": recent_n,
                "recent_by_reason": recent,
                "window_s": cfg.guard_window_s,
                "clamped": info.get("guard_clamped", 0),
                "clamps": info.get("guard_clamps", ""),
            },
            "control_keys": keys,
        }
        return robot, by_service

    def names(self) -> list[str]:
        procs, _ = self.supervisor_state()
        with self._lock:
            return sorted(set(self._services) | set(procs or ()))

    def _describe(
        self, name: str, procs: dict | None, sup_error: str, now: float, robot_why: list[str]
    ) -> dict[str, Any]:
        rec = self._services.get(name) or ServiceRecord(name)
        proc = procs.get(name) if procs is not None else None
        why: list[str] = []
        on_bus = name in self._services or name not in (
            procs or {}
        )  # programs like the router hold no token
        if on_bus:
            if rec.alive is None:
                why.append("never seen on the bus (no liveliness token)")
            elif not rec.alive:
                why.append(
                    f"liveliness token gone {now - rec.alive_changed:.1f} s ago "
                    "(process died or its link to the router is cut)"
                )
        if proc is not None and proc["state"] not in ("RUNNING",):
            why.append(
                f"supervisor: {proc['state']} {proc['description'] or proc['spawnerr']}".rstrip()
            )
        elif procs is None and sup_error:
            why.append(sup_error)
        beat = rec.heartbeat
        age = now - rec.heartbeat_received if beat is not None else None
        stale = False
        if on_bus:
            if beat is None:
                stale = True
                why.append("no heartbeat received yet")
            elif age is not None and age > self.cfg.stale_after_s:
                stale = True
                why.append(
                    f"heartbeat {age:.1f} s old (max {self.cfg.stale_after_s:.1f} s): "
                    "main loop hung, process gone or link cut"
                )
        stale_inputs = []
        for topic in self._inputs.get(name, ()):
            t_age = self._topic_age(topic, now)
            if t_age > self.cfg.topic_stale_after_s:
                stale_inputs.append(topic)
                why.append(
                    f"input {topic} "
                    + (
                        "never received"
                        if t_age == float("inf")
                        else f"stale: last sample {t_age:.1f} s ago"
                    )
                )
        if beat is not None and isinstance(beat.info.get("stale_inputs"), (list, tuple)):
            for topic in beat.info["stale_inputs"]:
                if topic not in stale_inputs:
                    stale_inputs.append(str(topic))
        why.extend(robot_why)
        if on_bus:
            up = bool(rec.alive) and (proc is None or proc["state"] in ("RUNNING", "STARTING"))
        else:
            up = proc is not None and proc["state"] == "RUNNING"
        return {
            "name": name,
            "up": up,
            "stale": stale,
            "ok": up and not stale and not stale_inputs and not robot_why,
            "why": why,
            "liveliness": {None: "never seen", True: "alive", False: "gone"}[rec.alive],
            "liveliness_changed_s_ago": round(now - rec.alive_changed, 3)
            if rec.alive is not None
            else None,
            "supervisor": proc,
            "heartbeat_age_s": round(age, 3) if age is not None else None,
            "state": beat.state if beat else None,
            "pid": beat.pid if beat else (proc or {}).get("pid"),
            "uptime_s": round(beat.uptime_s, 2) if beat else None,
            "rates_hz": beat.rates_hz if beat else {},
            "latencies_ms": beat.latencies_ms if beat else {},
            "errors": beat.errors if beat else {},
            "last_error": beat.last_error if beat else "",
            "info": beat.info if beat else {},
            "stale_inputs": stale_inputs,
            "heartbeats": rec.heartbeats,
            "restarts_seen": max(0, len(rec.pids) - 1),
        }

    def summary(self) -> dict[str, Any]:
        doc = self.status()
        services = doc["services"]
        bad = [name for name, s in services.items() if not s["ok"]]
        return {
            "up": sum(s["up"] for s in services.values()),
            "total": len(services),
            "not_ok": bad,
            "robot_ok": doc["robot"]["ok"],
            "robot_why": doc["robot"]["why"],
        }

    def heartbeat(self, requests: int) -> None:
        s = self.summary()
        self.bus.heartbeat(
            "running" if not s["not_ok"] and s["robot_ok"] else "degraded",
            rates_hz={"keys": float(len(self._keys))},
            info={
                "services_up": s["up"],
                "services": s["total"],
                "http_requests": requests,
                "not_ok": ",".join(s["not_ok"]),
                "robot_why": "; ".join(s["robot_why"]),
            },
        )

    def close(self) -> None:
        for sub in (self._data_sub, self._alive_sub):
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self.bus.close()
