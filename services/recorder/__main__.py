"""``python -m services.recorder --out-dir recordings [--autostart --task pick]``."""

import tyro

from services.recorder.service import RecorderConfig, run

if __name__ == "__main__":
    run(tyro.cli(RecorderConfig))
