"""``python -m services.robot.cameras --bus.connect tcp/127.0.0.1:7447 [--rate-hz 15]``.

Prints the run's summary as one JSON line on exit.
"""

import json

import tyro

from common.lifecycle import bounded_exit
from services.robot.cameras import CamerasConfig, run

if __name__ == "__main__":
    with bounded_exit():
        print(json.dumps(run(tyro.cli(CamerasConfig))), flush=True)
