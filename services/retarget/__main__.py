"""``python -m services.retarget --help``: run the retarget (SKR) service."""

import logging

import tyro

from common.lifecycle import bounded_exit
from services.retarget.service import RetargetConfig, run

logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
with bounded_exit():
    run(tyro.cli(RetargetConfig, description=__doc__))
