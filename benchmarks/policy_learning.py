"""Acceptance 2: CPU training on a synthetic task whose correct action depends on the image.

The blob task (``services/policy/synthetic.py``): a red blob's place in the wrist images
sets the left TCP's motion and gripper width. Prints the denoising-loss drop and the
held-out chunk errors of the policy and of the mean-action baseline; last line JSON.

Run: ``python -m benchmarks.policy_learning [--steps 800] [--prediction-type sample]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch

from services.policy.synthetic import learning_check


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--horizon", type=int, default=48)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--prediction-type", default="sample", choices=("sample", "epsilon"))
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    threads = args.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        res = learning_check(
            tmp,
            steps=args.steps,
            horizon=args.horizon,
            image_size=args.image_size,
            prediction_type=args.prediction_type,
            num_threads=threads,
            progress=True,
        )
    res["wall_s"] = round(time.monotonic() - t0, 1)
    print(
        f"denoising loss {res['loss_first']:.4f} -> {res['loss_final']:.5f}"
        f" ({res['loss_drop_ratio']:.1f}x)"
    )
    print(
        f"held-out translation error: policy {res['policy_err_m'] * 1e3:.2f} mm, mean-action"
        f" baseline {res['mean_baseline_err_m'] * 1e3:.2f} mm (left TCP:"
        f" {res['policy_left_tcp_err_m'] * 1e3:.2f} vs"
        f" {res['mean_baseline_left_tcp_err_m'] * 1e3:.2f} mm)"
    )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
