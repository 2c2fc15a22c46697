"""``python -m services.robot [robot:mujoco | robot:unitree --robot.network-interface enp3s0]``."""

import json

import tyro

from common.lifecycle import bounded_exit
from services.robot.service import RobotServiceConfig, run

if __name__ == "__main__":
    with bounded_exit():
        print(json.dumps(run(tyro.cli(RobotServiceConfig))), flush=True)
