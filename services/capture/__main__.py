"""``python -m services.capture --sources sim [--sim.num-keypoints 7]``."""

import tyro

from services.capture.service import CaptureConfig, run

if __name__ == "__main__":
    counts = run(tyro.cli(CaptureConfig))
    print("capture: published " + ", ".join(f"{k.rsplit('/', 2)[-2:]}={v}" for k, v in counts.items()), flush=True)
