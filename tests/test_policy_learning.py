"""Acceptance 2 (short): the policy learns an image-dependent action on CPU."""

from __future__ import annotations

import torch

from services.policy.synthetic import learning_check

torch.set_num_threads(1)


def test_policy_learns_image_dependent_action(tmp_path):
    res = learning_check(
        tmp_path,
        steps=450,
        episodes=24,
        rows=12,
        image_size=32,
        horizon=16,
        down_dims=(32, 64, 128),
        batch_size=16,
        lr=2e-3,
    )
    print(res)
    assert res["loss_drop_ratio"] >= 10.0, res
    assert res["policy_err_m"] < res["mean_baseline_err_m"], res
