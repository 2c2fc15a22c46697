"""Policy inference latency on this machine beside the executed horizon's duration.

Times one chunk (batch 1: a 224 x 224 left/right image pair and a 3-frame q_low history -> H = 48 x
47-D) for the small CNN and the DINOv2 ViT-S/14 encoder (random weights: the cost does not depend on
their values) with DDIM 16 and 8 steps, on the default U-Net (down_dims 64, 128, 256), and for
reference with Diffusion Policy's 256, 512, 1024. The executed horizon is executed_steps / keypoint
rate; the default configuration (the service's defaults) must finish inside it, or the robot would
run out of steps before the next chunk arrives.

Run: ``python -m benchmarks.policy_latency``; the last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from services.policy.config import PolicyConfig, ServiceConfig
from services.policy.diffusion import DiffusionPolicy


def time_policy(encoder: str, steps: int, repeats: int, down_dims=None) -> float:
    torch.manual_seed(0)
    cfg = (
        PolicyConfig(encoder=encoder)
        if down_dims is None
        else PolicyConfig(encoder=encoder, down_dims=down_dims)
    )
    policy = DiffusionPolicy(cfg).eval()
    images = torch.randint(0, 256, (1, 2, 3, 224, 224), dtype=torch.uint8)
    q_low = torch.zeros(1, 3, 15)
    gen = torch.Generator().manual_seed(0)
    policy.sample(images, q_low, steps=steps, generator=gen)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.sample(images, q_low, steps=steps, generator=gen)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    svc, pol = ServiceConfig(), PolicyConfig()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    rate_hz = 1.0 / pol.step_dt_s
    executed_ms = svc.executed_steps / rate_hz * 1e3
    load = os.getloadavg()[0]
    res = {}
    for enc, tag in (("cnn", "cnn"), ("dinov2_vits14", "dinov2s")):
        for steps in (16, 8):
            res[f"{tag}_ddim{steps}_ms"] = round(time_policy(enc, steps, args.repeats), 1)
            print(
                f"{enc:>14} DDIM {steps:2d}: {res[f'{tag}_ddim{steps}_ms']:8.1f} ms (median of"
                f" {args.repeats})"
            )
    for enc, tag in (("cnn", "cnn"), ("dinov2_vits14", "dinov2s")):
        key = f"{tag}_ddim16_unet1024_ms"
        res[key] = round(time_policy(enc, 16, max(1, args.repeats // 2), (256, 512, 1024)), 1)
        print(f"{enc:>14} DDIM 16, Diffusion Policy's U-Net (256, 512, 1024): {res[key]:8.1f} ms")
    tag = "cnn" if pol.encoder == "cnn" else "dinov2s"
    default_ms = res[f"{tag}_ddim{pol.inference_steps}_ms"]
    print(
        f"executed horizon: {svc.executed_steps} steps at {rate_hz:.0f} Hz = {executed_ms:.1f} ms; "
        f"default ({pol.encoder}, DDIM {pol.inference_steps}) {default_ms:.1f} ms -> "
        f"{'fits' if default_ms < executed_ms else 'DOES NOT FIT'}"
    )
    print(
        f"threads {torch.get_num_threads()}, 1-min load average at start {load:.2f} "
        "(other work on this machine inflates these figures)"
    )
    print(
        json.dumps(
            {
                **res,
                "default_ms": default_ms,
                "executed_horizon_ms": round(executed_ms, 1),
                "default": f"{pol.encoder}_ddim{pol.inference_steps}",
                "executed_steps": svc.executed_steps,
                "keypoint_rate_hz": round(rate_hz, 2),
                "fits": default_ms < executed_ms,
                "threads": torch.get_num_threads(),
                "load_avg_1min": round(load, 2),
            }
        )
    )


if __name__ == "__main__":
    main()
