"""The HTTP side: FastAPI routes over a :class:`~services.status.monitor.Monitor`.

Read-only by default. The control endpoints (recording start/stop, forwarded to the
recorder's Zenoh queryable) answer 403 unless a bearer token is configured, and 401
unless the request carries it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import os
from typing import Any

import zenoh
from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from common.topics import recorder_control_key
from services.status.monitor import Monitor

__all__ = ["create_app", "recorder_command"]

_bearer = HTTPBearer(auto_error=False)


def recorder_command(
    session: zenoh.Session,
    robot_id: str,
    command: str,
    timeout_s: float,
    params: dict[str, str] | None = None,
) -> list[Any]:
    """Send ``command`` (start/stop/...) to the recorder's queryable; returns its replies.

    The query carries ``cmd=<command>`` (plus ``params``) as selector parameters and the
    same as a JSON payload; replies are decoded as JSON where they are JSON.
    """
    body = {"cmd": command, **(params or {})}
    parameters = ";".join(f"{k}={v}" for k, v in body.items())
    replies = session.get(
        zenoh.Selector(recorder_control_key(robot_id), parameters),
        payload=json.dumps(body).encode(),
        timeout=timeout_s,
    )
    out: list[Any] = []
    for reply in replies:
        if reply.ok is not None:
            raw = reply.ok.payload.to_bytes()
            try:
                out.append(json.loads(raw))
            except ValueError:
                out.append(raw.decode(errors="replace"))
        else:
            assert reply.err is not None  # a reply is a sample or an error
            out.append({"error": reply.err.payload.to_bytes().decode(errors="replace")})
    return out


def create_app(monitor: Monitor) -> FastAPI:
    cfg = monitor.cfg
    token = cfg.token or os.environ.get(cfg.token_env) or None
    requests = {"n": 0}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async def beat() -> None:  # the event loop is this service's main loop
            while True:
                await asyncio.to_thread(monitor.heartbeat, requests["n"])
                await asyncio.sleep(cfg.heartbeat_period_s)

        task = asyncio.create_task(beat())
        yield
        task.cancel()

    app = FastAPI(
        title="bifrost status",
        version="1",
        description="What runs, what is stale and why. Read-only unless a control token is set.",
        lifespan=lifespan,
    )

    @app.middleware("http")
    async def count(request: Request, call_next):
        requests["n"] += 1
        return await call_next(request)

    def authorize(creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        if token is None:
            raise HTTPException(
                403,
                f"control endpoints are disabled; set {cfg.token_env} (or --token) "
                "on the status service to enable them",
            )
        if creds is None or not hmac.compare_digest(creds.credentials.encode(), token.encode()):
            raise HTTPException(
                401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    @app.get("/health")
    def health() -> dict[str, Any]:
        """Liveness of the status service itself plus a one-line summary."""
        return {"status": "ok", "robot_id": cfg.bus.robot_id, **monitor.summary()}

    @app.get("/status")
    def status() -> dict[str, Any]:
        """Every service (up/down, heartbeat age, state, rates, errors, why) and the robot: ``ok``
        only while no service is failing, the controller is not in hold or damping, no e-stop
        is latched, the bridge neither damps nor runs its standby nor rejects commands, and
        every control key (and the keypoint key) has one publisher; ``robot.why`` names each
        that holds.
        """
        doc = monitor.status()
        return {
            "robot_id": cfg.bus.robot_id,
            "ok": doc["ok"],
            "stale_after_s": cfg.stale_after_s,
            "robot": doc["robot"],
            "services": doc["services"],
        }

    @app.get("/services/{name}")
    def service(name: str) -> dict[str, Any]:
        """One service; 404 names the known services."""
        services = monitor.services()
        if name not in services:
            raise HTTPException(
                404, f"service {name!r} is unknown; known services: {', '.join(services) or 'none'}"
            )
        return services[name]

    @app.get("/topics")
    def topics() -> dict[str, Any]:
        """Observed keys under the robot's prefix: rate [Hz], age [s], counts."""
        return {"robot_id": cfg.bus.robot_id, "topics": monitor.topics()}

    @app.post("/recording/{command}", dependencies=[Depends(authorize)])
    def recording(command: str, task: str | None = None) -> dict[str, Any]:
        """Start or stop a recording episode (needs the bearer token)."""
        if command not in ("start", "stop"):
            raise HTTPException(
                404, f"recording command {command!r} is unknown; commands: start, stop"
            )
        replies = recorder_command(
            monitor.bus.session,
            cfg.bus.robot_id,
            command,
            cfg.recorder_timeout_s,
            {"task": task} if task and command == "start" else None,
        )
        if not replies:
            raise HTTPException(
                503,
                f"no recorder answered on {recorder_control_key(cfg.bus.robot_id)} "
                f"within {cfg.recorder_timeout_s} s; is the recorder running?",
            )
        return {"command": command, "replies": replies}

    return app
