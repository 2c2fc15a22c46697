"""``python -m services.policy --checkpoint runs/p1/last.pt [--calibration latency.json]``."""

import tyro

from services.policy.config import ServiceConfig
from services.policy.service import run

if __name__ == "__main__":
    run(tyro.cli(ServiceConfig))
