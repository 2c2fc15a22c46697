"""``python -m services.capture [source:sim [--source.num-keypoints 7] | source:rig]``."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported: headless wrist cameras

import tyro  # noqa: E402

from common.lifecycle import bounded_exit  # noqa: E402
from services.capture.service import CaptureConfig, run  # noqa: E402

if __name__ == "__main__":
    with bounded_exit():
        counts = run(tyro.cli(CaptureConfig))
        print(
            "capture: published "
            + ", ".join(f"{k.rsplit('/', 2)[-2:]}={v}" for k, v in counts.items()),
            flush=True,
        )
