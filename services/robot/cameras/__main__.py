"""``python -m services.robot.cameras --bus.connect tcp/127.0.0.1:7447 [camera:opencv]``.

Prints the run's summary as one JSON line on exit; a camera that cannot be opened exits 1
with the typed error's message.
"""

import json

import tyro

from common.errors import BifrostError
from common.lifecycle import bounded_exit
from services.robot.cameras import CamerasConfig, run

if __name__ == "__main__":
    with bounded_exit():
        try:
            print(json.dumps(run(tyro.cli(CamerasConfig))), flush=True)
        except BifrostError as err:
            raise SystemExit(f"cameras: {type(err).__name__}: {err}") from None
