"""Policy networks: DINOv2 checkpoint format, U-Net shapes, DDIM sampling, EMA."""

from __future__ import annotations

import pytest
import torch

from common.errors import AssetError
from services.policy.config import PolicyConfig
from services.policy.diffusion import EMA, DiffusionPolicy, ddim_timesteps
from services.policy.model import ConditionalUnet1D, SmallCNN, dinov2_vits14, load_dinov2_state_dict

torch.set_num_threads(1)


def official_vits14_state_dict() -> dict[str, torch.Tensor]:
    """Random weights under the key names and shapes of facebookresearch/dinov2's dinov2_vits14."""
    g = torch.Generator().manual_seed(0)
    d, hidden = 384, 1536
    shapes = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1 + 37 * 37, d),
        "mask_token": (1, d),
        "patch_embed.proj.weight": (d, 3, 14, 14),
        "patch_embed.proj.bias": (d,),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    for i in range(12):
        p = f"blocks.{i}."
        shapes.update(
            {
                p + "norm1.weight": (d,),
                p + "norm1.bias": (d,),
                p + "attn.qkv.weight": (3 * d, d),
                p + "attn.qkv.bias": (3 * d,),
                p + "attn.proj.weight": (d, d),
                p + "attn.proj.bias": (d,),
                p + "ls1.gamma": (d,),
                p + "norm2.weight": (d,),
                p + "norm2.bias": (d,),
                p + "mlp.fc1.weight": (hidden, d),
                p + "mlp.fc1.bias": (hidden,),
                p + "mlp.fc2.weight": (d, hidden),
                p + "mlp.fc2.bias": (d,),
                p + "ls2.gamma": (d,),
            }
        )
    return {k: torch.randn(s, generator=g) * 0.02 for k, s in shapes.items()}


def test_dinov2_loads_official_format_strictly(tmp_path):
    state = official_vits14_state_dict()
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)
    model = dinov2_vits14().eval()
    load_dinov2_state_dict(model, path)
    assert torch.equal(model.pos_embed, state["pos_embed"])
    assert torch.equal(model.get_parameter("blocks.11.ls2.gamma"), state["blocks.11.ls2.gamma"])
    x = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        tokens = model.forward_tokens(x)
        assert tokens.shape == (1, 1 + 16 * 16, 384)  # pos-embed interpolated 37x37 -> 16x16
        assert model(x).shape == (1, 384)
    assert model.interpolate_pos_encoding(37, 37) is model.pos_embed

    bad = dict(state)
    bad["blocks.0.attn.qkv.weight"] = bad.pop("blocks.0.attn.qkv.weight")[:10]
    torch.save(bad, path)
    with pytest.raises(AssetError):
        load_dinov2_state_dict(dinov2_vits14(), path)
    with pytest.raises(AssetError, match="do not exist"):
        load_dinov2_state_dict(dinov2_vits14(), tmp_path / "missing.pth")


def test_unet_and_cnn_shapes():
    unet = ConditionalUnet1D(47, 32, 16, (32, 64, 128), 5, 8)
    y = unet(torch.randn(3, 48, 47), torch.tensor([0, 5, 99]), torch.randn(3, 32))
    assert y.shape == (3, 48, 47)
    assert SmallCNN(224, (8, 8, 8, 8, 8), 16)(torch.randn(2, 3, 224, 224)).shape == (2, 16)


def test_ddim_sample_and_ema():
    assert ddim_timesteps(100, 16)[0] == 90 and ddim_timesteps(100, 16)[-1] == 0
    assert ddim_timesteps(100, 8) == [84, 72, 60, 48, 36, 24, 12, 0]
    cfg = PolicyConfig(down_dims=(32, 64, 128), cnn_channels=(8, 8, 8, 8, 8), feature_dim=16)
    policy = DiffusionPolicy(cfg)
    images = torch.randint(0, 256, (2, 2, 3, 224, 224), dtype=torch.uint8)
    q_low = torch.randn(2, 3, 15)
    loss = policy.loss(images, q_low, torch.randn(2, 48, 47))
    loss.backward()
    for steps in (16, 8):
        out = policy.sample(images, q_low, steps=steps, generator=torch.Generator().manual_seed(0))
        assert out.shape == (2, 48, 47) and torch.isfinite(out).all()
    a = policy.sample(images, q_low, generator=torch.Generator().manual_seed(1))
    b = policy.sample(images, q_low, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)  # seeded sampling is deterministic
    ema = EMA(policy)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)
    ema.update(policy)  # decay 0 at step 0: a copy
    assert torch.equal(next(ema.model.parameters()), next(policy.parameters()))
    ema.step = 10_000
    assert 0.99 < ema.decay() <= 0.9999
