"""``python -m services.capture [source:sim | source:task | source:rig] [--dry-run]``."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported: headless wrist cameras

import tyro  # noqa: E402

from common.lifecycle import bounded_exit  # noqa: E402
from services.capture.service import CaptureConfig, check_devices, run  # noqa: E402

if __name__ == "__main__":
    cfg = tyro.cli(CaptureConfig)
    if cfg.dry_run:
        raise SystemExit(0 if check_devices(cfg) else 1)
    with bounded_exit():
        counts = run(cfg)
        print(
            "capture: published "
            + ", ".join(f"{k.rsplit('/', 2)[-2:]}={v}" for k, v in counts.items()),
            flush=True,
        )
