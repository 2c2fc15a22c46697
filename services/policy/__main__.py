"""``python -m services.policy --checkpoint runs/p1/last.pt [--calibration latency.json]``."""

import tyro

from common.lifecycle import bounded_exit
from services.policy.config import ServiceConfig
from services.policy.service import run

if __name__ == "__main__":
    with bounded_exit():
        run(tyro.cli(ServiceConfig))
