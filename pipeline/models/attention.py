"""Attention capture, rollout and artifact handling for timm ViTs (pure torch helpers).

Capture uses forward hooks, so one ordinary `forward_features` call yields every
layer's softmax attention (hooked at `attn.attn_drop`, which only sees it when
fused attention is off), the qkv projections and block outputs of the layers
asked for. Nothing here reads files or keeps global state; the `attend` stage
composes these functions and tests run them on tiny random ViTs.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from timm.models.vision_transformer import Attention


@dataclass
class Captured:
    """What one forward pass left behind (indices are block indices, 0-based)."""

    attn_mean: list[torch.Tensor] = field(default_factory=list)  # per layer (B,T,T) f32, heads averaged
    last_attn: torch.Tensor | None = None  # (B,h,T,T) last layer, heads kept
    qkv: dict[int, torch.Tensor] = field(default_factory=dict)  # layer -> (B,T,3,h,hd)
    tokens: dict[int, torch.Tensor] = field(default_factory=dict)  # layer -> block output (B,T,D)


def _unfused_forward(attn: torch.nn.Module):
    """timm's unfused attention path (same maths, same hook points: `qkv`, `attn_drop`) with
    contiguous batched matmuls, which on CPUs is markedly faster than timm's strided ones.
    Calls with a mask (or gated attention) go to timm's own forward."""
    original = type(attn).forward

    def forward(x: torch.Tensor, attn_mask: torch.Tensor | None = None, is_causal: bool = False, **kw):
        if attn_mask is not None or is_causal or kw or getattr(attn, "gate", None) is not None:
            return original(attn, x, attn_mask=attn_mask, is_causal=is_causal, **kw)
        b, n, _ = x.shape
        h = attn.num_heads
        q, k, v = attn.qkv(x).view(b, n, 3, h, -1).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        hd = q.shape[-1]
        q, k, v = (t.reshape(b * h, n, hd) for t in (q, k, v))
        a = torch.bmm(q * attn.scale, k.transpose(1, 2)).softmax(-1)
        a = attn.attn_drop(a.view(b, h, n, n))
        out = torch.bmm(a.reshape(b * h, n, n), v).view(b, h, n, hd).transpose(1, 2).reshape(b, n, -1)
        return attn.proj_drop(attn.proj(attn.norm(out)))

    return forward


@contextlib.contextmanager
def capture(
    model: torch.nn.Module, qkv_layers: set[int] = frozenset(), token_layers: set[int] = frozenset()
) -> Iterator[Captured]:
    """Hook every block of a timm ViT for the duration of the `with` block.

    Fused attention is switched off on the model's own blocks (never globally) and
    restored afterwards; for timm's standard `Attention` the unfused path runs as
    `_unfused_forward`. Layer indices may be negative (from the end).
    """
    blocks = list(model.blocks)
    n = len(blocks)
    qkv_layers = {i % n for i in qkv_layers}
    token_layers = {i % n for i in token_layers}
    cap = Captured()
    handles = []
    fused = [b.attn.fused_attn for b in blocks]

    def on_attn(i: int):
        def hook(_m, _inp, out):
            cap.attn_mean.append(out.float().mean(1))
            if i == n - 1:
                cap.last_attn = out.float()

        return hook

    def on_qkv(i: int, heads: int):
        def hook(_m, _inp, out):
            b, t, _ = out.shape
            cap.qkv[i] = out.float().reshape(b, t, 3, heads, -1)  # float32 under autocast too

        return hook

    def on_block(i: int):
        def hook(_m, _inp, out):
            cap.tokens[i] = out.float()

        return hook

    try:
        for i, b in enumerate(blocks):
            b.attn.fused_attn = False
            if type(b.attn) is Attention:
                b.attn.forward = _unfused_forward(b.attn)
            handles.append(b.attn.attn_drop.register_forward_hook(on_attn(i)))
            if i in qkv_layers:
                handles.append(b.attn.qkv.register_forward_hook(on_qkv(i, b.attn.num_heads)))
            if i in token_layers:
                handles.append(b.register_forward_hook(on_block(i)))
        yield cap
    finally:
        for h in handles:
            h.remove()
        for b, f in zip(blocks, fused, strict=True):
            b.attn.fused_attn = f
            b.attn.__dict__.pop("forward", None)


def keep_top(attn: torch.Tensor, fraction: float) -> torch.Tensor:
    """Zero all but the `ceil(fraction * T)` largest weights of each row.

    Per row, not per matrix: every token keeps its own strongest context. A
    per-matrix threshold lets a few very peaked rows (CLS, high-norm artifact
    columns) take the whole budget and leaves most patch rows empty, i.e. the
    identity after the skip connection, so rollout would stop mixing exactly
    where the object structure is.
    """
    t = attn.shape[-1]
    k = max(1, min(t, math.ceil(fraction * t)))
    if k >= t:
        return attn
    idx = attn.topk(k, dim=-1).indices
    return torch.zeros_like(attn).scatter_(-1, idx, attn.gather(-1, idx))


def rollout(
    attn_mean: list[torch.Tensor] | torch.Tensor,
    top_fraction: float = 0.1,
    neutral: torch.Tensor | None = None,
) -> torch.Tensor:
    """Attention rollout, eq. (1): prod over layers of norm_rows(top(A_l) + I), float32.

    `attn_mean`: per layer (B,T,T) head-averaged softmax attention, first layer
    first. `neutral`: optional (B,T) bool of tokens whose rows and columns are
    zeroed in every layer before filtering (high-norm artifacts): they then
    neither receive nor pass on attention, only their skip connection.
    Returns (B,T,T): row i = how much output token i depends on input token j,
    i.e. A'_L @ ... @ A'_1.
    """
    first = attn_mean[0]
    b, t, _ = first.shape
    result = torch.eye(t, device=first.device, dtype=torch.float32).expand(b, t, t)
    keep = None
    if neutral is not None and bool(neutral.any()):
        keep = (~neutral).float()
        keep = keep[:, :, None] * keep[:, None, :]
    k = max(1, min(t, math.ceil(top_fraction * t)))
    for layer, a in enumerate(attn_mean):
        a = a.float()
        if keep is not None:
            a = a * keep
        # top-k of each row, + I, rows renormalised: the row sum is sum(top-k) + 1
        vals, idx = a.topk(k, dim=-1)
        scale = 1.0 / (vals.sum(-1, keepdim=True) + 1.0)
        step = torch.zeros_like(a).scatter_(-1, idx, vals * scale)
        step.diagonal(dim1=-2, dim2=-1).add_(scale.squeeze(-1))
        result = step if layer == 0 else torch.bmm(step, result)
    return result


def patch_rollout(full: torch.Tensor, num_prefix: int) -> torch.Tensor:
    """Restrict a (B,T,T) rollout to patch tokens (B,N,N), rows renormalised to sum to 1
    (the prefix tokens' share is dropped, so rows stay comparable across backbones)."""
    r = full[:, num_prefix:, num_prefix:]
    return r / r.sum(-1, keepdim=True).clamp_min(1e-12)


def high_norm_tokens(norms: torch.Tensor, threshold: float) -> torch.Tensor:
    """(B,N) patch-token norms -> (B,N) bool: norm above `threshold` x the frame's median.

    DINOv2's artifact tokens (Darcet et al., "Vision Transformers Need Registers")
    have norms several times the typical patch token; the median is robust to
    their few percent of the grid.
    """
    med = norms.median(dim=-1, keepdim=True).values
    return norms > threshold * med


def fill_from_neighbours(values: torch.Tensor, mask: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Replace masked patches of (B,N,C) `values` by the mean of their unmasked 3x3
    neighbours (else the frame's unmasked mean). `mask` is (B,N) bool."""
    if not bool(mask.any()):
        return values
    b, n, c = values.shape
    gh, gw = grid
    v = values.float()
    ok = (~mask).float()
    img = (v * ok[..., None]).transpose(1, 2).reshape(b, c, gh, gw)
    cnt = ok.reshape(b, 1, gh, gw)
    kern = torch.ones(1, 1, 3, 3, device=v.device)
    s = F.conv2d(img.reshape(b * c, 1, gh, gw), kern, padding=1).reshape(b, c, n).transpose(1, 2)
    k = F.conv2d(cnt, kern, padding=1).reshape(b, n, 1)
    frame_mean = (v * ok[..., None]).sum(1, keepdim=True) / ok.sum(1).clamp_min(1)[:, None, None]
    fill = torch.where(k > 0, s / k.clamp_min(1), frame_mean.expand(b, n, c))
    return torch.where(mask[..., None], fill, v).to(values.dtype)
