"""The `attend` stage: one frozen backbone forward per frame, keeping what SOFT reads.

From a single `forward_features` call with hooks (pipeline/models/attention.py) it keeps
patch features of a chosen layer and facet, the last layer's keys, CLS
attention per head, CLS token and token norms, and the attention rollout of
eq. (1) over patch tokens. Prefix tokens (CLS, registers) take part in the
rollout product but are cut from every per-patch array. ConvNeXt has no
attention: it writes last-stage features only (SOFT*), see docs/attend.md.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.stage import Stage, param
from pipeline.models.attention import capture, fill_from_neighbours, high_norm_tokens, patch_rollout, rollout
from pipeline.models.backbones import DEFAULT_BACKBONE, BackboneInfo, backbone_info, load_backbone
from pipeline.models.devices import resolve_device

FACETS = ("token", "key", "query", "value")
QKV_INDEX = {"query": 0, "key": 1, "value": 2}  # order inside timm's fused qkv projection
Precision = Literal["float32", "bfloat16"]
PRECISIONS = get_args(Precision)


@dataclass(frozen=True)
class BackboneParams:
    name: str = param(DEFAULT_BACKBONE, help="backbone name (see pipeline/models/backbones.py BACKBONES)")
    weights: str | None = param(
        None, help="local checkpoint (.safetensors or .pth) instead of embedded/hub weights", file=True
    )
    device: str = param("auto", help="auto (cuda when available), cpu, cuda, cuda:1, ...", fingerprint=False)
    input_size: int = param(
        0, help="0: frames as ingested (rounded to a multiple of the patch size); N: resized to NxN"
    )
    cache_dir: str | None = param(
        None,
        help="where converted embedded weights are cached (default $SOFT_CACHE_DIR or ~/.cache/soft-features)",
        fingerprint=False,
    )
    precision: Precision = param(
        "float32",
        help="the forward's arithmetic: bfloat16 runs it under autocast, 1.8x less CPU a frame on a CPU "
        "with AVX512-BF16 and 4.4x slower on one without; features within 1-2% (docs/attend.md)",
    )

    def __post_init__(self) -> None:
        backbone_info(self.name)  # unknown name -> error listing the names
        if self.input_size < 0:
            raise ValueError(f"input_size must be >= 0, got {self.input_size}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")


@dataclass(frozen=True)
class Params:
    backbone: BackboneParams = param(BackboneParams(), help="which backbone and how to run it")
    batch_size: int = param(16, help="frames per forward pass", fingerprint=False)
    threads: int = param(
        0,
        help="torch intra-op threads during compute (0: every core this process may use; a fixed count "
        "keeps results bit-identical across schedulers)",
        fingerprint=False,
    )
    layer: int = param(-1, help="block whose tokens give attend/feats (negative: from the end)")
    facet: Literal["token", "key", "query", "value"] = param(
        "token", help="feats facet: token|key|query|value"
    )
    top_fraction: float = param(0.1, help="rollout: fraction of each attention row kept per layer")
    rollout_dtype: Literal["float16", "none"] = param(
        "float16", help="float16, or none to skip attend/rollout"
    )
    artifacts: bool = param(True, help="detect and neutralise high-norm artifact tokens")
    artifact_threshold: float = param(2.0, help="artifact: last-layer token norm > this x the frame's median")

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0 < self.top_fraction <= 1:
            raise ValueError(f"top_fraction must be in (0, 1], got {self.top_fraction}")
        if self.facet not in FACETS:
            raise ValueError(f"facet must be one of {', '.join(FACETS)}, got {self.facet!r}")


@dataclass
class _Loaded:
    model: torch.nn.Module
    info: BackboneInfo
    device: torch.device
    lock: threading.Lock  # hooks live on the shared model: one forward at a time


@functools.lru_cache(maxsize=4)
def _load(bp: BackboneParams) -> _Loaded:
    model, info = load_backbone(bp.name, bp.weights, bp.input_size or None, bp.cache_dir)
    device = resolve_device(bp.device)
    if bp.precision == "bfloat16" and device.type == "cpu" and not cpu_has_bfloat16():
        warnings.warn(
            "attend: backbone.precision=bfloat16 on a CPU without native bfloat16 (AVX512-BF16 or AMX): "
            "torch emulates it, which is slower than float32; set backbone.precision=float32",
            stacklevel=2,
        )
    return _Loaded(model.to(device), info, device, threading.Lock())


def cpu_has_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (oneDNN's check), so autocast pays off."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def forward_precision(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """The backbone forward's arithmetic. bfloat16 keeps float32 weights and runs matmuls and
    convolutions in bfloat16 (torch.autocast); the hooks hand float32 on (attention.capture), so
    the rollout and everything after the forward stay float32."""
    if precision == "float32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def has_attention(config: Any) -> bool:
    """For downstream `enabled(config)`: whether the configured backbone has attention."""
    return backbone_info(config.params("attend").backbone.name).has_attention


def target_size(h: int, w: int, patch: int, input_size: int, name: str) -> tuple[int, int]:
    """Network input size: `input_size` square, or the frame's size, rounded to the nearest
    multiple of the patch size (never below one patch)."""
    th, tw = (input_size, input_size) if input_size else (h, w)
    if th < patch or tw < patch:
        what = f"input_size {input_size}" if input_size else f"frame size {h}x{w}"
        raise ValueError(f"{what} is smaller than one {patch}x{patch} patch of backbone {name!r}")
    return max(1, round(th / patch)) * patch, max(1, round(tw / patch)) * patch


def preprocess(frames: np.ndarray, info: BackboneInfo, input_size: int, device: torch.device) -> torch.Tensor:
    """(F,H,W,3) uint8 -> normalised (F,3,h,w) float32 with h, w multiples of the patch size."""
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames/image must be (F,H,W,3) uint8, got {frames.shape} {frames.dtype}")
    _, h, w, _ = frames.shape
    th, tw = target_size(h, w, info.patch_size, input_size, info.name)
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device).permute(0, 3, 1, 2).float().div_(255)
    if (th, tw) != (h, w):
        x = F.interpolate(x, size=(th, tw), mode="bilinear", antialias=True, align_corners=False)
    mean = torch.tensor(info.mean, device=device).view(1, 3, 1, 1)
    std = torch.tensor(info.std, device=device).view(1, 3, 1, 1)
    return (x - mean) / std


@contextlib.contextmanager
def _threads(n: int) -> Iterator[None]:
    # Always set the count: torch's default differs between a Dask worker process and the main one, and
    # CPU kernels' reduction order (so the last bit of a float16 result) depends on it.
    n = n if n > 0 else len(os.sched_getaffinity(0))
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def vit_outputs(
    model: torch.nn.Module, info: BackboneInfo, x: torch.Tensor, p: Params
) -> dict[str, torch.Tensor]:
    """All attend arrays for one batch of a timm ViT (torch, on the model's device)."""
    n_blocks = len(model.blocks)
    last = n_blocks - 1
    layer = p.layer % n_blocks
    if not -n_blocks <= p.layer < n_blocks:
        raise ValueError(f"layer {p.layer} out of range for {info.name} ({n_blocks} blocks)")
    pre = info.num_prefix_tokens
    qkv_layers = {last} | ({layer} if p.facet != "token" else set())
    with (
        capture(model, qkv_layers=qkv_layers, token_layers={last, layer}) as cap,
        forward_precision(x.device, p.backbone.precision),
    ):
        out = model.forward_features(x).float()
    gh, gw = x.shape[-2] // info.patch_size, x.shape[-1] // info.patch_size
    b = x.shape[0]

    norms = cap.tokens[last][:, pre:].norm(dim=-1)
    if p.artifacts:
        artifact = high_norm_tokens(norms, p.artifact_threshold)
    else:
        artifact = torch.zeros_like(norms, dtype=torch.bool)
    if p.facet == "token":
        # Final norm on any layer, like DINOv2's get_intermediate_layers(norm=True).
        feats = (out if layer == last else model.norm(cap.tokens[layer]))[:, pre:]
    else:
        feats = cap.qkv[layer][:, pre:, QKV_INDEX[p.facet]].flatten(2)
    keys = cap.qkv[last][:, pre:, 1].flatten(2)
    cls_attn = cap.last_attn[:, :, 0, pre:]  # (B,h,N)
    res = {
        "attend/cls_token": out[:, 0].float(),
        "attend/token_norms": norms.float(),
        "attend/artifact": artifact,
        "attend/grid_shape": torch.tensor([gh, gw], dtype=torch.int16).expand(b, 2),
    }
    if p.rollout_dtype != "none":
        neutral = F.pad(artifact, (pre, 0), value=False)
        res["attend/rollout"] = patch_rollout(rollout(cap.attn_mean, p.top_fraction, neutral), pre)
    if p.artifacts:
        grid = (gh, gw)
        feats = fill_from_neighbours(feats, artifact, grid)
        keys = fill_from_neighbours(keys, artifact, grid)
        cls_attn = fill_from_neighbours(cls_attn.transpose(1, 2), artifact, grid).transpose(1, 2)
    res.update({"attend/feats": feats, "attend/keys": keys, "attend/cls_attn": cls_attn})
    return res


def cnn_outputs(model: torch.nn.Module, x: torch.Tensor, p: Params) -> dict[str, torch.Tensor]:
    """ConvNeXt (SOFT*): last-stage feature map as patches; it also serves as keys (the ODIN
    and flat-pool baselines read keys), the pooled head feature as CLS token."""
    with forward_precision(x.device, p.backbone.precision):
        fmap = model.forward_features(x)  # (B,C,gh,gw)
        cls = model.forward_head(fmap, pre_logits=True).float()
    fmap = fmap.float()
    b, _, gh, gw = fmap.shape
    feats = fmap.flatten(2).transpose(1, 2)
    norms = feats.norm(dim=-1)
    return {
        "attend/feats": feats,
        "attend/keys": feats,
        "attend/cls_token": cls,
        "attend/token_norms": norms.float(),
        "attend/artifact": torch.zeros_like(norms, dtype=torch.bool),
        "attend/grid_shape": torch.tensor([gh, gw], dtype=torch.int16).expand(b, 2),
    }


DTYPES = {
    "attend/feats": np.float16,
    "attend/keys": np.float16,
    "attend/cls_attn": np.float16,
    "attend/rollout": np.float16,
    "attend/cls_token": np.float32,
    "attend/token_norms": np.float32,
    "attend/artifact": np.bool_,
    "attend/grid_shape": np.int16,
}


def compute(params: Params, inputs: Any, state: Any = None) -> dict[str, np.ndarray]:
    frames = inputs["frames/image"]
    loaded = _load(params.backbone)
    model, info = loaded.model, loaded.info
    parts: dict[str, list[np.ndarray]] = {}
    with loaded.lock, _threads(params.threads), torch.inference_mode():
        for start in range(0, len(frames), params.batch_size):
            x = preprocess(
                frames[start : start + params.batch_size], info, params.backbone.input_size, loaded.device
            )
            out = vit_outputs(model, info, x, params) if info.has_attention else cnn_outputs(model, x, params)
            for k, v in out.items():
                parts.setdefault(k, []).append(v.to(DTYPES_TORCH[k]).cpu().numpy())
    if not parts:  # an empty chunk: nothing to compute, shapes unknown
        raise ValueError("attend: no frames in this chunk")
    return {k: np.concatenate(v).astype(DTYPES[k], copy=False) for k, v in parts.items()}


DTYPES_TORCH = {
    k: {np.float16: torch.float16, np.float32: torch.float32, np.bool_: torch.bool, np.int16: torch.int16}[v]
    for k, v in DTYPES.items()
}


def written(params: Params) -> tuple[str, ...]:
    """The arrays this configuration produces (ConvNeXt: no attention arrays)."""
    names = [n for n in DTYPES if n not in ("attend/cls_attn", "attend/rollout")]
    if backbone_info(params.backbone.name).has_attention:
        names.append("attend/cls_attn")
        if params.rollout_dtype != "none":
            names.append("attend/rollout")
    return tuple(names)


STAGE = Stage(
    name="attend",
    params=Params,
    reads=("frames/image",),
    writes=(
        "attend/feats",
        "attend/keys",
        "attend/cls_token",
        "attend/token_norms",
        "attend/artifact",
        "attend/grid_shape",
    ),
    optional_writes=("attend/cls_attn", "attend/rollout"),
    compute=compute,
    version="1",
    helpers=(
        "pipeline.models.attention",
        "pipeline.models.backbones",
        "pipeline.models.embedded",
        "pipeline.models.devices",
        "pipeline.core.paths",
    ),
    doc=__doc__ or "",
)
