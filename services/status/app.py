"""The HTTP side: FastAPI routes over a :class:`~services.status.monitor.Monitor`.

Read-only by default. The control endpoints (recording start/stop, forwarded to the
recorder's Zenoh queryable) answer 403 unless a bearer token is configured, and 401
unless the request carries it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import os
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from common.realtime import Ticker
from common.recording import RecorderCommandError, RecorderUnreachableError, recorder_command
from services.status.monitor import Monitor

__all__ = ["create_app"]

_bearer = HTTPBearer(auto_error=False)


def create_app(monitor: Monitor) -> FastAPI:
    cfg = monitor.cfg
    token = cfg.token or os.environ.get(cfg.token_env) or None
    requests = {"n": 0}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async def beat() -> None:  # the event loop is this service's main loop
            ticker = Ticker(cfg.heartbeat_period_s)
            while True:
                await asyncio.to_thread(monitor.heartbeat, requests["n"])
                await asyncio.sleep(ticker.advance())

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
        """Start or stop a recording episode (needs the bearer token).

        Returns the recorder's reply; 503 when no recorder answers within
        ``recorder_timeout_s``, 409 when it refuses (e.g. ``stop`` with no episode).
        """
        if command not in ("start", "stop"):
            raise HTTPException(
                404, f"recording command {command!r} is unknown; commands: start, stop"
            )
        fields = {"task": task} if task and command == "start" else {}
        try:
            reply = recorder_command(
                monitor.bus.session,
                cfg.bus.robot_id,
                command,
                timeout_s=cfg.recorder_timeout_s,
                **fields,
            )
        except RecorderUnreachableError as e:
            raise HTTPException(503, str(e)) from e
        except RecorderCommandError as e:  # the recorder answered and refused
            raise HTTPException(409, str(e)) from e
        return {"command": command, "reply": reply}

    return app
