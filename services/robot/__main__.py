"""``python -m services.robot --backend mujoco --bus.connect tcp/127.0.0.1:7447``."""

import json

import tyro

from common.lifecycle import bounded_exit
from services.robot.service import RobotServiceConfig, run

if __name__ == "__main__":
    with bounded_exit():
        print(json.dumps(run(tyro.cli(RobotServiceConfig))), flush=True)
