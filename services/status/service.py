"""Run the status service: a Monitor on the bus and uvicorn serving the app."""

from __future__ import annotations

import uvicorn

from services.status.app import create_app
from services.status.config import StatusConfig
from services.status.monitor import Monitor

__all__ = ["run"]


def run(cfg: StatusConfig) -> None:
    monitor = Monitor(cfg)
    try:
        server = uvicorn.Server(uvicorn.Config(create_app(monitor), host=cfg.host, port=cfg.port,
                                               log_level="warning", access_log=False))
        print(f"bifrost status on http://{cfg.host}:{cfg.port} (robot {cfg.bus.robot_id})", flush=True)
        server.run()
    finally:
        monitor.close()
