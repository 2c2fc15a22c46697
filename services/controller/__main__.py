"""``python -m services.controller --tracker.name twist2 --bus.connect tcp/127.0.0.1:7447``.

Prints the run's summary as one JSON line on exit.
"""

import json

import tyro

from common.lifecycle import bounded_exit
from services.controller.config import ControllerConfig
from services.controller.service import run

if __name__ == "__main__":
    with bounded_exit():
        print(json.dumps(run(tyro.cli(ControllerConfig))), flush=True)
