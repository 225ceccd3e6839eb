"""Attention capture and rollout on tiny random timm ViTs, against references computed by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer

from pipeline.models.attention import (
    capture,
    fill_from_neighbours,
    high_norm_tokens,
    keep_top,
    patch_rollout,
    rollout,
)


def tiny_vit(reg_tokens: int = 0, seed: int = 0) -> VisionTransformer:
    torch.manual_seed(seed)
    m = VisionTransformer(
        img_size=32, patch_size=8, embed_dim=32, depth=3, num_heads=4, num_classes=0, reg_tokens=reg_tokens
    )
    return m.eval()


@pytest.mark.parametrize("reg_tokens", [0, 2])
def test_captured_attention_equals_softmax_of_q_k(reg_tokens: int) -> None:
    m = tiny_vit(reg_tokens)
    x = torch.randn(2, 3, 32, 32)
    norm1_out: dict[int, torch.Tensor] = {}
    hooks = [
        b.norm1.register_forward_hook(lambda _m, _i, o, i=i: norm1_out.__setitem__(i, o))
        for i, b in enumerate(m.blocks)
    ]
    with torch.inference_mode(), capture(m, qkv_layers={-1}) as cap:
        m.forward_features(x)
    for h in hooks:
        h.remove()
    t = 1 + reg_tokens + 16
    assert len(cap.attn_mean) == 3
    for i, blk in enumerate(m.blocks):
        with torch.inference_mode():
            qkv = F.linear(norm1_out[i], blk.attn.qkv.weight, blk.attn.qkv.bias)  # (B,T,3*D)
            q, k, _ = qkv.reshape(2, t, 3, 4, 8).permute(2, 0, 3, 1, 4)
            ref = torch.softmax(q @ k.transpose(-1, -2) / np.sqrt(8), dim=-1)  # (B,h,T,T)
        torch.testing.assert_close(cap.attn_mean[i], ref.mean(1), rtol=1e-5, atol=1e-6)
        if i == 2:
            torch.testing.assert_close(cap.last_attn, ref, rtol=1e-5, atol=1e-6)
            keys = cap.qkv[2][:, :, 1].flatten(2)
            torch.testing.assert_close(keys, qkv[..., 32:64])


def test_capture_leaves_model_as_it_was() -> None:
    m = tiny_vit()
    x = torch.randn(1, 3, 32, 32)
    with torch.inference_mode():
        before = m.forward_features(x)
        with capture(m, token_layers={0}) as cap:
            during = m.forward_features(x)
        after = m.forward_features(x)
    assert all(b.attn.fused_attn for b in m.blocks) == all(b.attn.fused_attn for b in tiny_vit().blocks)
    assert not any(b.attn.attn_drop._forward_hooks for b in m.blocks)
    assert not any("forward" in b.attn.__dict__ for b in m.blocks)  # timm's own forward again
    torch.testing.assert_close(before, during, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(before, after)
    assert cap.tokens[0].shape == (1, 17, 32)


def test_keep_top_keeps_the_k_largest_of_each_row() -> None:
    a = torch.rand(3, 20, 20)
    kept = keep_top(a, 0.1)  # ceil(2.0) = 2 per row
    assert ((kept > 0).sum(-1) == 2).all()
    top2 = a.sort(-1, descending=True).values[..., :2]
    torch.testing.assert_close(kept.sort(-1, descending=True).values[..., :2], top2)
    assert torch.equal(keep_top(a, 1.0), a)


def _reference_rollout(attn: list[np.ndarray], fraction: float) -> np.ndarray:
    """Direct product of filtered matrices for one frame: argsort filter, +I, row norm."""
    t = attn[0].shape[0]
    k = int(np.ceil(fraction * t))
    mats = []
    for a in attn:
        f = np.zeros_like(a)
        idx = np.argsort(-a, axis=1)[:, :k]
        np.put_along_axis(f, idx, np.take_along_axis(a, idx, axis=1), axis=1)
        f = f + np.eye(t)
        mats.append(f / f.sum(1, keepdims=True))
    return np.linalg.multi_dot(mats[::-1])  # A_L ... A_1


def test_rollout_equals_direct_product_of_filtered_matrices() -> None:
    m = tiny_vit(reg_tokens=2)
    with torch.inference_mode(), capture(m) as cap:
        m.forward_features(torch.randn(2, 3, 32, 32))
    full = rollout(cap.attn_mean, top_fraction=0.1)
    for f in range(2):
        ref = _reference_rollout([a[f].double().numpy() for a in cap.attn_mean], 0.1)
        np.testing.assert_allclose(full[f].numpy(), ref, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(full.sum(-1), torch.ones(2, 19))
    patches = patch_rollout(full, num_prefix=3)
    assert patches.shape == (2, 16, 16)
    torch.testing.assert_close(patches.sum(-1), torch.ones(2, 16))
    expect = full[:, 3:, 3:] / full[:, 3:, 3:].sum(-1, keepdim=True)
    torch.testing.assert_close(patches, expect)


def test_neutral_tokens_neither_receive_nor_pass_attention() -> None:
    a = [torch.softmax(torch.randn(1, 10, 10) * 3, -1) for _ in range(4)]
    neutral = torch.zeros(1, 10, dtype=torch.bool)
    neutral[0, 4] = True
    r = rollout(a, 0.5, neutral)
    e4 = torch.zeros(10)
    e4[4] = 1
    torch.testing.assert_close(r[0, :, 4], e4)
    torch.testing.assert_close(r[0, 4, :], e4)
    plain = rollout(a, 0.5)
    assert (plain[0, :, 4] - e4).abs().sum() > 0.1  # without neutralising, others draw on token 4


def test_high_norm_tokens_and_neighbour_fill() -> None:
    norms = torch.tensor([[1.0, 1.1, 0.9, 5.0, 1.0, 1.2]])
    assert high_norm_tokens(norms, 2.0).tolist() == [[False, False, False, True, False, False]]
    values = torch.arange(9, dtype=torch.float32).reshape(1, 9, 1)
    mask = torch.zeros(1, 9, dtype=torch.bool)
    mask[0, 4] = True  # centre of a 3x3 grid: mean of the other 8 = 4
    values[0, 4] = 100.0
    out = fill_from_neighbours(values, mask, (3, 3))
    assert out[0, 4, 0] == pytest.approx(4.0)
    torch.testing.assert_close(out[0, :4], values[0, :4])
