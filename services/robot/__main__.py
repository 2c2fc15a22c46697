"""``python -m services.robot --backend mujoco --bus.connect tcp/127.0.0.1:7447``."""

import json

import tyro

from services.robot.service import RobotServiceConfig, run

if __name__ == "__main__":
    print(json.dumps(run(tyro.cli(RobotServiceConfig))), flush=True)
