"""`background`: drop recurring, unchanging background patches using reference frames (paper 3.2).

Following Amir et al. (dino-vit-features co-segmentation), salient patches by CLS
attention are foreground and the rest background, pooled over m reference frames
drawn from the dataset's own demonstrations. A frame's patch then gets

    score = mean top-k cos(key, reference bg keys) - mean top-k cos(key, reference fg keys)

and is kept when score <= threshold. Cosine on L2-normalised last-layer keys is what
Amir et al. compare ("key" facet, normalised descriptors); taking the difference to the
nearest fg keys, rather than bg similarity alone, makes the score scale-free across
datasets: 0 means "equally like the reference background and foreground". The
top-k mean (k small) is a nearest-neighbour vote that one odd reference patch cannot flip.

Saliency: mean CLS-to-patch attention over the chosen heads (all by default). With
``saliency="mass"`` (default) the foreground is the smallest set of patches holding
`saliency_threshold` of the attention mass, DINO's own visualisation rule, which needs
no per-backbone scale; ``saliency="minmax"`` thresholds the min-max-scaled map as
Amir et al. do. Per-patch saliency is noisy (the weaker half of an object falls
outside the mass, a bright background corner inside), so, as Amir et al. vote salient
k-means clusters of descriptors rather than single patches, the pooled reference keys
are clustered (`vote_clusters`, seeded k-means) and every patch of a cluster takes the
cluster's label: fg when at least `vote` of its patches are salient (``vote_clusters=0``
uses the per-patch labels as they are). DINOv2's high-norm artifact tokens (attend/artifact) take CLS
attention regardless of content, so they are excluded from the saliency scaling and
from both reference sets, and are never kept in a frame.

**Scenes.** A dataset may mix scenes (several tasks, lab set-ups, a moved camera), and a
background learnt from all of them at once matches furniture of one scene to objects
of another. The reference frames are therefore grouped by scene first: each frame's
background descriptor is the mean of its unit keys over the non-salient patches,
the descriptors are clustered
(Ward linkage) into 2..`max_scenes` groups, and the grouping with the best mean
silhouette is taken when that silhouette reaches `scene_silhouette` (0.7, Kaufman and
Rousseeuw's "strong structure"), else the dataset is one scene. 0.5 ("reasonable") split
every measured dataset, single scenes included (best silhouettes 0.40-0.66), into
views rather than scenes, which cost 0.14 FG-ARI on one tuning scene and gained 0.21 on
another (docs/discovery.md). Each scene gets
its own fg/bg keys and its own held-out Otsu threshold, and every frame is scored
against the scene of its nearest reference frame (`background/scene`). The grouping
reads only the patches CLS attention does not single out (the furniture), so an arm
in another pose is not another scene; the nearest reference is found by the whole view.

Backbones without CLS attention (SOFT*, e.g. ConvNeXt) skip this stage, as the paper does.
The paper also skips it for supervised ViTs (DeiT); those have CLS attention, so here
that is the user's choice: ``--set background.enabled=false``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from sklearn.cluster import KMeans

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Arrays, FitContext, Stage, param
from pipeline.models.backbones import backbone_info
from pipeline.models.devices import device_param, resolve_device


@dataclass(frozen=True)
class Params:
    enabled: bool = param(True, help="run background removal (off: cluster sees every patch)")
    n_reference: int = param(30, help="m, reference frames drawn from the demonstrations")
    seed: int = param(0, help="seed for the reference frames and the key subsample")
    heads: tuple[int, ...] = param((), help="CLS-attention heads averaged for saliency; empty = all")
    saliency: Literal["mass", "minmax"] = param("mass", help="how a saliency map becomes fg/bg")
    saliency_threshold: float = param(
        0.6, help="mass: fraction of attention mass that is fg; minmax: fg above this scaled value"
    )
    vote_clusters: int = param(20, help="k-means clusters of reference keys voted fg/bg; 0 = per patch")
    vote: float = param(0.5, help="a key cluster is fg when at least this fraction of it is salient")
    max_keys: int = param(4096, help="at most this many reference keys per set (fg, bg), subsampled")
    top_k: int = param(3, help="nearest reference keys averaged per set")
    threshold_rule: Literal["otsu", "fixed"] = param(
        "otsu", help="otsu: threshold from the reference frames' held-out scores; fixed: `threshold`"
    )
    threshold: float = param(0.0, help="fixed rule: keep patches with score <= threshold (score in [-2, 2])")
    grow: float = param(
        0.0,
        help="hysteresis: a patch scoring up to this fraction of the way from the threshold to the "
        "scene's background median is kept too when it touches (8-connected) a kept patch; 0 = off",
    )
    max_scenes: int = param(4, help="most scenes the reference frames are grouped into; 1 = one scene")
    scene_silhouette: float = param(
        0.7, help="least mean silhouette for the reference frames to count as several scenes"
    )
    device: str = device_param("where the key similarities run")

    def __post_init__(self) -> None:
        if self.n_reference < 1:
            raise ConfigError(f"background.n_reference must be >= 1, got {self.n_reference}")
        if self.saliency not in ("mass", "minmax"):
            raise ConfigError(f"background.saliency must be 'mass' or 'minmax', got {self.saliency!r}")
        if not 0 < self.saliency_threshold < 1:
            raise ConfigError(
                f"background.saliency_threshold must be in (0, 1), got {self.saliency_threshold}"
            )
        if self.vote_clusters < 0 or not 0 < self.vote <= 1:
            raise ConfigError("background.vote_clusters must be >= 0 and background.vote in (0, 1]")
        if self.threshold_rule not in ("otsu", "fixed"):
            raise ConfigError(
                f"background.threshold_rule must be 'otsu' or 'fixed', got {self.threshold_rule!r}"
            )
        if self.max_keys < 1 or self.top_k < 1:
            raise ConfigError("background.max_keys and background.top_k must be >= 1")
        if self.max_scenes < 1:
            raise ConfigError(f"background.max_scenes must be >= 1, got {self.max_scenes}")
        if not -1 <= self.scene_silhouette <= 1:
            raise ConfigError(f"background.scene_silhouette must be in [-1, 1], got {self.scene_silhouette}")
        if not 0 <= self.grow <= 1:
            raise ConfigError(f"background.grow must be in [0, 1] (0 = off), got {self.grow}")


# --- reference frames -------------------------------------------------------------------------


def select_fit_frames(p: Params, ctx: FitContext) -> np.ndarray:
    """m global frame indices spread over episodes: episodes get m/E frames each (stratified in time).

    With more episodes than m, m episodes are drawn (seeded) and one frame taken from each.
    """
    rng = np.random.default_rng(p.seed)
    starts = np.asarray(ctx.episode_from, dtype=np.int64)
    stops = np.asarray(ctx.episode_to, dtype=np.int64)
    lengths = stops - starts
    eps = np.flatnonzero(lengths > 0)
    if eps.size == 0:
        return np.zeros(0, dtype=np.int64)
    m = min(p.n_reference, int(lengths.sum()))
    if eps.size > m:
        eps = np.sort(rng.choice(eps, size=m, replace=False))
    quota = np.full(eps.size, m // eps.size)
    quota[: m % eps.size] += 1
    # Episodes too short for their quota hand the rest to longer ones.
    quota = np.minimum(quota, lengths[eps])
    while quota.sum() < m:
        room = np.flatnonzero(quota < lengths[eps])
        quota[room[0]] += 1
    picks = []
    for e, q in zip(eps, quota):
        if q == 0:
            continue
        # One frame from each of q equal segments of the episode: spread over the demonstration.
        edges = np.linspace(0, lengths[e], q + 1)
        lo, hi = np.floor(edges[:-1]).astype(np.int64), np.floor(edges[1:]).astype(np.int64)
        hi = np.maximum(hi, lo + 1)
        picks.append(starts[e] + lo + (rng.random(q) * (hi - lo)).astype(np.int64))
    return np.unique(np.concatenate(picks))


# --- saliency and fit -------------------------------------------------------------------------


def saliency_foreground(cls_attn: np.ndarray, artifact: np.ndarray, p: Params) -> np.ndarray:
    """(N,) bool foreground of one frame from its CLS attention (h, N); artifacts never fg."""
    attn = np.asarray(cls_attn, dtype=np.float32)
    if p.heads:
        bad = [h for h in p.heads if not -attn.shape[0] <= h < attn.shape[0]]
        if bad:
            raise ConfigError(f"background.heads {bad} out of range for {attn.shape[0]} heads")
        attn = attn[list(p.heads)]
    sal = attn.mean(axis=0)
    valid = ~np.asarray(artifact, dtype=bool) & np.isfinite(sal)
    fg = np.zeros(sal.shape, dtype=bool)
    if not valid.any():
        return fg
    v = np.clip(sal[valid], 0.0, None)
    if p.saliency == "mass":
        total = v.sum()
        if total <= 0:
            return fg
        order = np.argsort(-v, kind="stable")
        cum = np.cumsum(v[order]) / total
        n_fg = int(np.searchsorted(cum, p.saliency_threshold) + 1)
        chosen = np.zeros(v.size, dtype=bool)
        chosen[order[:n_fg]] = True
    else:
        lo, hi = v.min(), v.max()
        chosen = (v - lo) / (hi - lo) > p.saliency_threshold if hi > lo else np.zeros(v.size, dtype=bool)
    fg[valid] = chosen
    return fg


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


def vote_foreground(keys: np.ndarray, salient: np.ndarray, p: Params) -> np.ndarray:
    """Per-patch fg after voting within k-means clusters of the (unit) keys."""
    if p.vote_clusters == 0 or keys.shape[0] <= p.vote_clusters:
        return salient
    rng = np.random.default_rng(p.seed)
    train = keys if keys.shape[0] <= 8192 else keys[rng.choice(keys.shape[0], size=8192, replace=False)]
    km = KMeans(n_clusters=p.vote_clusters, n_init=2, random_state=p.seed).fit(train)
    labels = km.predict(keys)
    counts = np.bincount(labels, minlength=p.vote_clusters)
    frac = np.bincount(labels, weights=salient.astype(np.float64), minlength=p.vote_clusters) / np.maximum(
        counts, 1
    )
    return frac[labels] >= p.vote


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold: the cut of a 1-D sample that maximises the between-class variance."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0 or v.min() == v.max():
        return float(v[0]) if v.size else 0.0
    hist, edges = np.histogram(v, bins=bins)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)[:-1].astype(np.float64)
    w1 = v.size - w0
    m0 = np.cumsum(hist * centres)[:-1] / np.maximum(w0, 1)
    m1 = ((hist * centres).sum() - np.cumsum(hist * centres)[:-1]) / np.maximum(w1, 1)
    between = w0 * w1 * (m0 - m1) ** 2
    return float(edges[1:-1][int(np.argmax(between))])


def held_out_scores(keys: np.ndarray, frame: np.ndarray, fg: np.ndarray, top_k: int) -> np.ndarray:
    """Backgroundness of every reference patch against the reference keys of the *other* frames.

    Scoring a reference patch against sets that contain its own key would give it
    cos = 1 to itself; leaving its frame out gives the scores a new frame would get.
    """
    t = torch.from_numpy(keys)
    out = np.zeros(keys.shape[0], dtype=np.float32)
    for f in np.unique(frame):
        own = frame == f
        rows = np.flatnonzero(own)
        sims = t[rows] @ t.T
        parts = []
        for sel in (~fg, fg):
            cols = torch.from_numpy(np.flatnonzero(sel & ~own))  # other frames' keys only
            k = min(top_k, int(cols.numel()))
            if k == 0:  # one frame holds every fg (or bg) key: nothing to compare with
                parts.append(torch.zeros(rows.size))
                continue
            parts.append(sims[:, cols].topk(k, dim=1).values.mean(1))
        out[rows] = (parts[0] - parts[1]).numpy()
    return out


MIN_SCENE_FRAMES = 2  # a scene's held-out threshold needs another frame to score against


def frame_descriptors(keys: np.ndarray, leave_out: np.ndarray | None = None) -> np.ndarray:
    """(F, Dk) unit mean of each frame's unit keys over the patches not in `leave_out` (F, N)."""
    unit = _unit(keys)
    if leave_out is None:
        return _unit(unit.mean(-2))
    use = ~np.asarray(leave_out, dtype=bool)
    return _unit((unit * use[..., None]).sum(-2) / np.maximum(use.sum(-1, keepdims=True), 1))


def group_scenes(descriptors: np.ndarray, max_scenes: int, min_silhouette: float) -> np.ndarray:
    """(F,) scene index of each reference frame: Ward clusters of the descriptors with the best mean
    silhouette over 2..max_scenes, when it reaches `min_silhouette`; else one scene (all 0)."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from sklearn.metrics import silhouette_score

    n = descriptors.shape[0]
    one = np.zeros(n, dtype=np.int64)
    top = min(max_scenes, n // MIN_SCENE_FRAMES)
    if top < 2:
        return one
    tree = linkage(np.asarray(descriptors, dtype=np.float64), method="ward")
    best, best_score = one, min_silhouette
    for k in range(2, top + 1):
        labels = fcluster(tree, t=k, criterion="maxclust") - 1
        sizes = np.bincount(labels)
        if labels.max() < 1 or sizes.min() < MIN_SCENE_FRAMES:
            continue
        score = silhouette_score(descriptors, labels, metric="cosine")
        if score >= best_score:
            best, best_score = labels, score
    _, first = np.unique(best, return_index=True)
    order = np.argsort(np.argsort(first))  # scenes numbered by their first reference frame
    return order[best]


def fit_scene(
    p: Params, keys: np.ndarray, cls_attn: np.ndarray, artifact: np.ndarray
) -> dict[str, np.ndarray]:
    """fg/bg reference keys and the threshold of one scene's reference frames."""
    pooled, salient, frame = [], [], []
    for i in range(keys.shape[0]):
        ok = ~artifact[i]
        pooled.append(_unit(keys[i])[ok])
        salient.append(saliency_foreground(cls_attn[i], artifact[i], p)[ok])
        frame.append(np.full(int(ok.sum()), i))
    allk = np.concatenate(pooled) if pooled else np.zeros((0, keys.shape[-1]), np.float32)
    frame_of = np.concatenate(frame) if frame else np.zeros(0, np.int64)
    fg = vote_foreground(allk, np.concatenate(salient) if salient else np.zeros(0, bool), p)
    rng = np.random.default_rng(p.seed)
    state = {}
    for name, sel in (("fg_keys", fg), ("bg_keys", ~fg)):
        chosen = allk[sel]
        if chosen.shape[0] == 0:
            raise ValueError(
                f"background: the {keys.shape[0]} reference frames have no "
                f"{'foreground' if name == 'fg_keys' else 'background'} patches; "
                f"check background.saliency_threshold ({p.saliency_threshold}), heads and vote"
            )
        if chosen.shape[0] > p.max_keys:
            chosen = chosen[np.sort(rng.choice(chosen.shape[0], size=p.max_keys, replace=False))]
        state[name] = chosen.astype(np.float16)
    scores = held_out_scores(allk, frame_of, fg, p.top_k) if keys.shape[0] > 1 else np.zeros(0)
    threshold = otsu_threshold(scores) if p.threshold_rule == "otsu" and scores.size else p.threshold
    above = scores[scores > threshold]
    state["threshold"] = np.array([threshold], dtype=np.float32)
    # where `grow` reaches: the median held-out score of what the threshold calls background
    state["background_median"] = np.array([np.median(above) if above.size else threshold], dtype=np.float32)
    return state


def fit(p: Params, inputs: Arrays) -> dict[str, np.ndarray]:
    """Per scene (module doc) its reference keys and threshold, concatenated with a scene index."""
    keys = np.asarray(inputs["attend/keys"])
    cls_attn = np.asarray(inputs["attend/cls_attn"])
    artifact = np.asarray(inputs["attend/artifact"], dtype=bool)
    # Scenes are told apart by their furniture: the keys CLS attention does not single out, so an
    # arm in another pose is the same scene. Frames are later assigned by their whole view.
    salient = np.stack([saliency_foreground(c, a, p) for c, a in zip(cls_attn, artifact)]).reshape(
        artifact.shape
    )
    scene = group_scenes(frame_descriptors(keys, salient | artifact), p.max_scenes, p.scene_silhouette)
    parts = [
        fit_scene(p, keys[scene == s], cls_attn[scene == s], artifact[scene == s]) for s in np.unique(scene)
    ]
    out = {
        name: np.concatenate([part[name] for part in parts])
        for name in ("fg_keys", "bg_keys", "threshold", "background_median")
    }
    for name in ("fg_keys", "bg_keys"):
        out[f"{name[:2]}_scene"] = np.concatenate(
            [np.full(part[name].shape[0], s, np.int16) for s, part in enumerate(parts)]
        )
    out["reference_descriptors"] = frame_descriptors(keys, artifact).astype(np.float16)
    out["reference_scene"] = scene.astype(np.int16)
    return out


# --- compute ----------------------------------------------------------------------------------


def backgroundness(
    keys: np.ndarray, fg_keys: np.ndarray, bg_keys: np.ndarray, top_k: int, device: str = "cpu"
) -> np.ndarray:
    """(..., N) score of frames' keys (..., N, Dk): top-k cos to bg minus top-k cos to fg.

    One batched matmul + topk per reference set for all frames of a chunk, on `device` (the
    backbone's): torch's matmul + topk was ~30 % faster than numpy's matmul + partition at
    N=784, 2x4096 keys, even per frame.
    """
    dev = resolve_device(device)
    q = torch.from_numpy(_unit(keys)).to(dev)
    scores = []
    for ref in (bg_keys, fg_keys):
        r = torch.from_numpy(np.ascontiguousarray(ref, dtype=np.float32)).to(dev)
        scores.append((q @ r.T).topk(min(top_k, ref.shape[0]), dim=-1).values.mean(-1))
    return (scores[0] - scores[1]).cpu().numpy().astype(np.float32)


def scene_of(keys: np.ndarray, artifact: np.ndarray | None, state: Arrays) -> np.ndarray:
    """(F,) the scene of the reference frame nearest each frame (all 0 for a one-scene fit)."""
    scenes = np.asarray(state.get("reference_scene", np.zeros(1, np.int16)))
    if scenes.max(initial=0) < 1:
        return np.zeros(keys.shape[0], dtype=np.int64)
    refs = _unit(np.asarray(state["reference_descriptors"]))
    return scenes[np.argmax(frame_descriptors(keys, artifact) @ refs.T, axis=1)].astype(np.int64)


def grow_kept(strong: np.ndarray, weak: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(F, N) hysteresis, as Canny links edges: the `weak` patches 8-connected (through weak
    patches) to a `strong` one join it. An object's edge patches score between an object's and the
    table's; a stray weak patch of furniture touches nothing kept and stays out."""
    import scipy.ndimage as ndi

    eight = ndi.generate_binary_structure(2, 2)
    out = np.asarray(strong, dtype=bool).copy()
    for i in range(out.shape[0]):
        w = (weak[i] | out[i]).reshape(grid)
        pieces, _ = ndi.label(w, structure=eight)
        linked = np.unique(pieces.reshape(-1)[out[i]])
        out[i] = np.isin(pieces.reshape(-1), linked[linked > 0])
    return out


def compute(p: Params, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    keys = np.asarray(inputs["attend/keys"])
    artifact = inputs.get("attend/artifact")
    fg_keys = _unit(state["fg_keys"])
    bg_keys = _unit(state["bg_keys"])
    if fg_keys.shape[1] != keys.shape[-1] or bg_keys.shape[1] != keys.shape[-1]:
        raise ValueError(
            f"background: reference keys are {fg_keys.shape[1]} wide but attend/keys are {keys.shape[-1]}; "
            "the fit state is from another backbone, rerun the stage"
        )
    thresholds = np.asarray(state["threshold"], dtype=np.float32).reshape(-1)  # fit chose them
    fg_scene = np.asarray(state.get("fg_scene", np.zeros(fg_keys.shape[0], np.int16)))
    bg_scene = np.asarray(state.get("bg_scene", np.zeros(bg_keys.shape[0], np.int16)))
    scene = scene_of(keys, artifact, state)
    score = np.zeros(keys.shape[:2], dtype=np.float32)
    keep = np.zeros(keys.shape[:2], dtype=bool)
    for s in np.unique(scene):
        rows = np.flatnonzero(scene == s)
        with torch.inference_mode():
            score[rows] = backgroundness(
                keys[rows], fg_keys[fg_scene == s], bg_keys[bg_scene == s], p.top_k, p.device
            )
        keep[rows] = score[rows] <= thresholds[s]
        if p.grow > 0:
            reach = thresholds[s] + p.grow * (float(state["background_median"][s]) - thresholds[s])
            grid = tuple(int(v) for v in np.asarray(inputs["attend/grid_shape"])[rows[0]])
            keep[rows] = grow_kept(keep[rows], score[rows] <= reach, grid)
    if artifact is not None:
        keep &= ~np.asarray(artifact, dtype=bool)
    return {"background/score": score, "background/keep": keep, "background/scene": scene.astype(np.int16)}


def summary(arrays: Arrays) -> str:
    """What the run summary says: the scenes found, each one's threshold and how much it kept."""
    keep = np.asarray(arrays["background/keep"], dtype=bool)
    thresholds = np.asarray(arrays["background/fit/threshold"]).reshape(-1)
    scene = np.asarray(arrays.get("background/scene", np.zeros(keep.shape[0], np.int16))).reshape(-1)
    per_frame = keep.mean(axis=1) if keep.size else np.zeros(1)
    line = (
        f"threshold {thresholds[0]:+.3f}, kept {keep.mean():.1%} of patches "
        f"(per frame {np.percentile(per_frame, 5):.0%}-{np.percentile(per_frame, 95):.0%}, 5th-95th percentile)"
    )
    if thresholds.size < 2:
        return line
    parts = [
        f"scene {s}: {int((scene == s).sum())} frames, threshold {thresholds[s]:+.3f}, "
        f"kept {keep[scene == s].mean() if (scene == s).any() else 0:.1%}"
        for s in range(thresholds.size)
    ]
    return f"{thresholds.size} scenes, kept {keep.mean():.1%} of patches; " + "; ".join(parts)


# --- enabled ----------------------------------------------------------------------------------


def backbone_has_cls_attention(name: str) -> bool:
    """Whether registry backbone `name` has a CLS token and attention (ConvNeXt has neither)."""
    info = backbone_info(name)
    return info.has_attention and info.has_cls


def enabled(config: Any) -> bool:
    return backbone_has_cls_attention(config.params("attend").backbone.name)


STAGE = Stage(
    name="background",
    params=Params,
    reads=("attend/keys", "attend/grid_shape"),
    optional_reads=("attend/artifact",),
    writes=("background/score", "background/keep", "background/scene"),
    helpers=("pipeline.models.backbones", "pipeline.models.embedded", "pipeline.models.devices"),
    compute=compute,
    version="2",
    fit=fit,
    fit_reads=("attend/keys", "attend/cls_attn", "attend/artifact"),
    select_fit_frames=select_fit_frames,
    enabled=enabled,
    summary=summary,
    summary_reads=("background/keep", "background/fit/threshold", "background/scene"),
    doc="Backgroundness of each patch vs CLS-saliency fg/bg keys of m reference frames.",
)
