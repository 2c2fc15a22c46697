"""What the bus says about every service: liveliness, heartbeats, observed key rates.

The monitor holds one Zenoh session (a :class:`~common.bus.Bus`, so the status service
has its own token and heartbeat), a liveliness subscriber with history on
``bifrost/<robot_id>/alive/*`` and one subscriber on ``bifrost/<robot_id>/**`` that
counts samples per key and decodes heartbeats. Supervisor state, when a supervisord
socket is configured, is read on request over its XML-RPC interface.

All ages are measured on this host's monotonic clock from when a sample *arrived*, so
clock offsets between hosts never make a service look fresh or stale.
"""

from __future__ import annotations

import threading
import time
import xmlrpc.client
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.bus import Bus, RateMeter
from common.errors import MessageError
from common.messages import Heartbeat, decode
from common.topics import HEARTBEAT, prefix, topic_for_key

from services.status.config import StatusConfig

__all__ = ["Monitor", "ServiceRecord", "SupervisorClient"]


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
        transport.timeout = timeout_s
        self._proxy = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=transport)
        self._lock = threading.Lock()

    def processes(self) -> dict[str, dict[str, Any]]:
        """Program name → {state, pid, description, ...}; raises OSError when unreachable."""
        with self._lock:
            infos = self._proxy.supervisor.getAllProcessInfo()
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
        self._services: dict[str, ServiceRecord] = {name: ServiceRecord(name) for name in cfg.expected}
        self._keys: dict[str, KeyRecord] = {}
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
            f"{self._prefix}/alive/*", self._on_alive, history=True)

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
        if topic_for_key(self.cfg.bus.robot_id, key) is not HEARTBEAT:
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
        ages = [now - rec.received for rec in self._keys.values()
                if (t := topic_for_key(self.cfg.bus.robot_id, rec.key)) is not None and t.name == topic_name]
        return min(ages) if ages else float("inf")

    def supervisor_state(self) -> tuple[dict[str, dict[str, Any]] | None, str]:
        if self.supervisor is None:
            return None, ""
        try:
            return self.supervisor.processes(), ""
        except (OSError, xmlrpc.client.Error) as err:
            return None, f"supervisor at {self.cfg.supervisor_url} unreachable: {err}"

    def services(self) -> dict[str, dict[str, Any]]:
        """Every known service (expected, seen on the bus or run by supervisord)."""
        procs, sup_error = self.supervisor_state()
        now = time.monotonic()
        with self._lock:
            names = set(self._services) | set(procs or ())
            out = {name: self._describe(name, procs, sup_error, now) for name in sorted(names)}
        return out

    def names(self) -> list[str]:
        procs, _ = self.supervisor_state()
        with self._lock:
            return sorted(set(self._services) | set(procs or ()))

    def _describe(self, name: str, procs: dict | None, sup_error: str, now: float) -> dict[str, Any]:
        rec = self._services.get(name) or ServiceRecord(name)
        proc = procs.get(name) if procs is not None else None
        why: list[str] = []
        on_bus = name in self._services or name not in (procs or {})  # programs like the router hold no token
        if on_bus:
            if rec.alive is None:
                why.append("never seen on the bus (no liveliness token)")
            elif not rec.alive:
                why.append(f"liveliness token gone {now - rec.alive_changed:.1f} s ago "
                           "(process died or its link to the router is cut)")
        if proc is not None and proc["state"] not in ("RUNNING",):
            why.append(f"supervisor: {proc['state']} {proc['description'] or proc['spawnerr']}".rstrip())
        elif procs is None and sup_error:
            why.append(sup_error)
        beat = rec.heartbeat
        age = now - rec.heartbeat_received if beat is not None else None
        stale = False
        if on_bus:
            if beat is None:
                stale = True
                why.append("no heartbeat received yet")
            elif age > self.cfg.stale_after_s:
                stale = True
                why.append(f"heartbeat {age:.1f} s old (max {self.cfg.stale_after_s:.1f} s): "
                           "main loop hung, process gone or link cut")
        stale_inputs = []
        for topic in self._inputs.get(name, ()):
            t_age = self._topic_age(topic, now)
            if t_age > self.cfg.topic_stale_after_s:
                stale_inputs.append(topic)
                why.append(f"input {topic} " + ("never received" if t_age == float("inf")
                                                 else f"stale: last sample {t_age:.1f} s ago"))
        if beat is not None and isinstance(beat.info.get("stale_inputs"), (list, tuple)):
            for topic in beat.info["stale_inputs"]:
                if topic not in stale_inputs:
                    stale_inputs.append(str(topic))
        if on_bus:
            up = bool(rec.alive) and (proc is None or proc["state"] in ("RUNNING", "STARTING"))
        else:
            up = proc is not None and proc["state"] == "RUNNING"
        return {
            "name": name,
            "up": up,
            "stale": stale,
            "ok": up and not stale and not stale_inputs,
            "why": why,
            "liveliness": {None: "never seen", True: "alive", False: "gone"}[rec.alive],
            "liveliness_changed_s_ago": round(now - rec.alive_changed, 3) if rec.alive is not None else None,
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
        services = self.services()
        bad = [name for name, s in services.items() if not s["ok"]]
        return {"up": sum(s["up"] for s in services.values()), "total": len(services), "not_ok": bad}

    def heartbeat(self, requests: int) -> None:
        s = self.summary()
        self.bus.heartbeat("running" if not s["not_ok"] else "degraded",
                           rates_hz={"keys": float(len(self._keys))},
                           info={"services_up": s["up"], "services": s["total"], "http_requests": requests,
                                 "not_ok": ",".join(s["not_ok"])})

    def close(self) -> None:
        for sub in (self._data_sub, self._alive_sub):
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self.bus.close()
