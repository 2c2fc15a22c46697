"""Run the status service: a Monitor on the bus and uvicorn serving the app."""

from __future__ import annotations

import os
import socket

import uvicorn

from services.status.app import create_app
from services.status.config import StatusConfig
from services.status.monitor import Monitor

__all__ = ["run"]


def _sockets(cfg: StatusConfig) -> list[socket.socket]:
    tcp = socket.socket(socket.AF_INET6 if ":" in cfg.host else socket.AF_INET, socket.SOCK_STREAM)
    tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    tcp.bind((cfg.host, cfg.port))
    socks = [tcp]
    if cfg.uds:
        if os.path.exists(cfg.uds):
            os.unlink(cfg.uds)
        unix = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        unix.bind(cfg.uds)
        os.chmod(cfg.uds, 0o660)
        socks.append(unix)
    return socks


def run(cfg: StatusConfig) -> None:
    monitor = Monitor(cfg)
    try:
        # Requests still open at SIGTERM get 1 s, so that the monitor's bus closes
        # well inside the process's exit deadline (common.lifecycle.EXIT_DEADLINE_S).
        server = uvicorn.Server(
            uvicorn.Config(
                create_app(monitor),
                log_level="warning",
                access_log=False,
                timeout_graceful_shutdown=1,
            )
        )
        where = f"http://{cfg.host}:{cfg.port}" + (f" and unix:{cfg.uds}" if cfg.uds else "")
        print(f"bifrost status on {where} (robot {cfg.bus.robot_id})", flush=True)
        server.run(sockets=_sockets(cfg))
    finally:
        monitor.close()
