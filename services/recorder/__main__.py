"""``python -m services.recorder --out-dir recordings [--autostart --task pick]``."""

import tyro

from common.lifecycle import bounded_exit
from services.recorder.service import RecorderConfig, run

if __name__ == "__main__":
    with bounded_exit():
        run(tyro.cli(RecorderConfig))
