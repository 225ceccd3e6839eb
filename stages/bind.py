"""`bind`: a fixed slot order for behaviour cloning (paper section 3.4).

Slots of a frame are an unordered set of varying size; a policy needs a fixed
vector. `fit` takes one reference demonstration (all its frames, in time
order), tracks its objects through the demo by Hungarian matching each frame's
slots to a running mean per object, and keeps the k* mean slots. `compute`
matches every frame's slots to those reference slots by Hungarian matching on
Euclidean distance (plus a colour term, below): each reference slot gets at most one frame slot, extra frame
slots (distractors, spurious clusters) are discarded, and a reference slot with
no match is zero-filled with present=False. As in the paper there is no
distance limit by default, so when an object is missing a distractor may take
its place; `max_distance` > 0 rejects matches farther than that.

Colour (`colour_weight`, default 0.25): a DINO slot feature says "cup" far
more than "red cup", so on a scene with a target and a distractor of the same
kind, feature distance alone swaps them in about 40% of frames (measured on
sim_pickupcup). The cost is therefore

    ||f - f_ref|| / s_f  +  colour_weight * ||c - c_ref|| / s_c

with c the slot's opponent chroma (R-G, (R+G)/2-B) of its mean colour, which
ignores the shading that moves a grey gripper between light and dark, and s_f,
s_c the median distance between the reference objects in each cue, so the
weight does not depend on the backbone's feature scale. colour_weight = 0 is
the paper's matching. The weight was chosen on the tune_* scenes (docs/slots.md).

A second vector, ``bind/vector_geom`` (feature set ``soft_geom``), is what a
policy can use more easily: per bound slot, the slot feature, a presence flag
and the object's geometry on the patch grid (centroid, area, box; from
``cluster/labels``, so it needs no CRF). A missing slot is filled with the
reference object's mean feature and mean geometry, with presence 0, so an
object that drops out for a frame moves the input by one flag instead of
jumping to zero (a DINOv2 slot's norm is in the tens). ``bind/geometry``
(feature set ``soft_where``) is the same without the features: presence and
geometry only, k*·8 numbers, to measure what the slot features add.

k*: the `k_star` parameter, or (0, the default) the median non-zero object count over the
reference demo's frames (the upper median of an even count). The paper gives no rule; the
mode (`k_star_rule="mode"`, ties towards more objects) was the default until it flipped on
one frame: on sim_pickupcup's reference demo 14 frames hold 4 segments and 13 hold 5, so the
mode bound 4 slots where the median binds 5, every slot was then always filled (its presence
flag carried nothing) and soft_where's BC success fell to 5/24 fresh scenes; with the median it
is 17/24 on the same scenes (docs/eval.md). The running means start from the first reference
frame holding at least k* objects (its k* largest by area when it has more).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist, pdist

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Arrays, FitContext, Stage, param
from stages.describe import geometry, slot_label_ids

# per bound slot in bind/vector_geom: feature (D), then these
GEOMETRY = ("present", "centroid_row", "centroid_col", "area", "box_r0", "box_c0", "box_r1", "box_c1")


@dataclass(frozen=True)
class BindParams:
    enabled: bool = param(True, help="bind slots to a reference demonstration")
    episode: int = param(-1, help="reference episode id; -1 picks one at random with `seed`")
    seed: int = param(0, help="seed of the random reference-episode pick")
    k_star: int = param(0, help="bound slots k*; 0 = from the reference demo's object counts (k_star_rule)")
    k_star_rule: Literal["median", "mode"] = param(
        "median", help="with k_star=0: the median or the most common object count of the reference demo"
    )
    max_distance: float = param(
        0.0, help="compute: a match whose feature distance exceeds this counts as missing; 0 = no limit"
    )
    colour_weight: float = param(
        0.25, help="weight of the slot colour (chroma) in the matching cost; 0 = features only (the paper)"
    )

    def __post_init__(self) -> None:
        if self.colour_weight < 0:
            raise ConfigError(
                f"bind.colour_weight must be >= 0 (0 = features only), got {self.colour_weight}"
            )
        if self.max_distance < 0:
            raise ConfigError(f"bind.max_distance must be >= 0 (0 = no limit), got {self.max_distance}")
        if self.k_star < 0:
            raise ConfigError(f"bind.k_star must be >= 0 (0 = from the data), got {self.k_star}")


def select_fit_frames(params: BindParams, ctx: FitContext) -> np.ndarray:
    """All frames of the reference episode: the explicit one, or a seeded random pick."""
    ids = np.asarray(ctx.episode_index)
    if ids.size == 0:
        raise ValueError("bind: the dataset has no episodes to pick a reference demonstration from")
    if params.episode >= 0:
        where = np.nonzero(ids == params.episode)[0]
        if where.size == 0:
            raise ValueError(
                f"bind.episode={params.episode} is not in the dataset; episodes are "
                f"{ids.min()}..{ids.max()} ({ids.size} in all)"
            )
        e = int(where[0])
    else:
        e = int(np.random.default_rng(params.seed).integers(ids.size))
    return np.arange(int(ctx.episode_from[e]), int(ctx.episode_to[e]), dtype=np.int64)


MIN_COLOUR_SCALE = 0.05  # chroma units; reference objects of (nearly) one colour must not blow the term up


def chroma(rgb: np.ndarray) -> np.ndarray:
    """(..., 2) opponent chroma (R-G, (R+G)/2-B) of (..., 3) RGB in [0, 1]."""
    rgb = np.asarray(rgb, np.float64)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return np.stack([r - g, (r + g) / 2 - b], axis=-1)


@dataclass(frozen=True)
class Cue:
    """What a slot is matched on: its feature and its chroma."""

    feature: np.ndarray  # (n, D)
    colour: np.ndarray  # (n, 2)


def cue_scales(reference: Cue) -> np.ndarray:
    """(feature, colour) scale: the median distance between distinct reference objects."""
    if len(reference.feature) < 2:
        return np.ones(2)
    return np.array(
        [
            max(float(np.median(pdist(reference.feature))), 1e-6),
            max(float(np.median(pdist(reference.colour))), MIN_COLOUR_SCALE),
        ]
    )


def _match(
    reference: Cue, slots: Cue, scales: np.ndarray, colour_weight: float, max_distance: float = 0.0
) -> tuple[np.ndarray, ...]:
    """(reference rows, slot rows) of the minimum-total-cost one-to-one matching.

    With `max_distance` > 0, pairs whose feature distance is larger are dropped
    after the matching (so a missing object is not filled by a far-away distractor).
    """
    if len(reference.feature) == 0 or len(slots.feature) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    distance = cdist(reference.feature, slots.feature)
    cost = distance / scales[0]
    if colour_weight > 0:
        cost = cost + colour_weight * cdist(reference.colour, slots.colour) / scales[1]
    r, c = linear_sum_assignment(cost)
    if max_distance > 0:
        near = distance[r, c] <= max_distance
        r, c = r[near], c[near]
    return r, c


def _k_star(params: BindParams, counts: np.ndarray, episode: str) -> int:
    if params.k_star > 0:
        if counts.max(initial=0) < params.k_star:
            raise ValueError(
                f"bind.k_star={params.k_star} but reference episode {episode} has at most "
                f"{counts.max(initial=0)} objects in a frame; lower k_star or pick another episode"
            )
        return params.k_star
    nonzero = np.sort(counts[counts > 0])
    if nonzero.size == 0:
        raise ValueError(
            f"bind: reference episode {episode} has no objects in any of its {counts.size} frames; "
            "pick another episode (bind.episode) or check the cluster stage"
        )
    if params.k_star_rule == "median":
        return int(nonzero[nonzero.size // 2])  # the upper median: an even split goes to more objects
    values, freq = np.unique(nonzero, return_counts=True)
    return int(values[freq == freq.max()].max())


def patch_geometry(labels: np.ndarray, n_slots: int) -> np.ndarray:
    """(F, K, 7) centroid, area and box on the patch grid of each describe slot (zero when unused)."""
    out = np.zeros((len(labels), n_slots, len(GEOMETRY) - 1), np.float32)
    for i, label_map in enumerate(labels):
        ids = slot_label_ids(label_map, n_slots)
        centroid, area, bbox = geometry(label_map, ids)
        out[i, : len(ids)] = np.concatenate([centroid, area[:, None], bbox], axis=1)
    return out


def fit(params: BindParams, inputs: Arrays) -> dict[str, np.ndarray]:
    slots = inputs["describe/slots"].astype(np.float32)
    colour = chroma(inputs["describe/colour"])
    valid = inputs["describe/valid"].astype(bool)
    area = inputs["describe/area"]
    geom = patch_geometry(inputs["cluster/labels"], slots.shape[1]).astype(np.float64)
    episodes = np.unique(inputs["frames/episode_index"])
    episode = ",".join(str(e) for e in episodes)
    counts = valid.sum(axis=1)
    k = _k_star(params, counts, episode)
    start = int(np.argmax(counts >= k))
    first = np.nonzero(valid[start])[0]
    first = np.sort(first[np.argsort(-area[start, first], kind="stable")[:k]])
    mean = Cue(slots[start, first].astype(np.float64), colour[start, first].copy())
    mean_geom = geom[start, first].copy()
    scales = cue_scales(mean)
    n = np.ones(k, np.int64)
    for t in range(len(slots)):
        if t == start:
            continue
        idx = np.nonzero(valid[t])[0]
        frame = Cue(slots[t, idx].astype(np.float64), colour[t, idx])
        r, c = _match(mean, frame, scales, params.colour_weight)
        n[r] += 1
        mean.feature[r] += (frame.feature[c] - mean.feature[r]) / n[r, None]
        mean.colour[r] += (frame.colour[c] - mean.colour[r]) / n[r, None]
        mean_geom[r] += (geom[t, idx[c]] - mean_geom[r]) / n[r, None]
    return {
        "reference": mean.feature.astype(np.float32),
        "reference_colour": mean.colour.astype(np.float32),
        "scales": cue_scales(mean).astype(np.float32),
        "reference_geometry": mean_geom.astype(np.float32),
        "matched_frames": n,
        "episode": episodes.astype(np.int64),
    }


def compute(params: BindParams, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    missing = [a for a in ("reference", "reference_colour", "scales", "reference_geometry") if a not in state]
    if missing:
        raise ValueError(f"bind: the fitted state lacks {missing}; run bind's fit first (--from bind)")
    reference = np.asarray(state["reference"], np.float32)
    reference_cue = Cue(reference, np.asarray(state["reference_colour"], np.float64))
    scales = np.asarray(state["scales"], np.float64)
    colour = chroma(inputs["describe/colour"])
    slots = inputs["describe/slots"]
    valid = inputs["describe/valid"].astype(bool)
    f, _, d = slots.shape
    k = reference.shape[0]
    if reference.shape[1] != d:
        raise ValueError(f"bind: reference slots are {reference.shape[1]} wide but describe/slots are {d}")
    bound = np.zeros((f, k, d), np.float32)
    assignment = np.full((f, k), -1, np.int16)
    for i in range(f):
        idx = np.nonzero(valid[i])[0]
        frame = Cue(slots[i, idx].astype(np.float32), colour[i, idx])
        r, c = _match(reference_cue, frame, scales, params.colour_weight, params.max_distance)
        assignment[i, r] = idx[c]
        bound[i, r] = slots[i, idx[c]]
    present = assignment >= 0
    geom = patch_geometry(inputs["cluster/labels"], slots.shape[1])
    rows = np.arange(f)[:, None]
    bound_geom = np.where(
        present[..., None], geom[rows, np.maximum(assignment, 0)], state["reference_geometry"]
    )
    filled = np.where(present[..., None], bound, reference)
    geometry = np.concatenate([present[..., None].astype(np.float32), bound_geom], axis=2)
    with_geom = np.concatenate([filled, geometry], axis=2)
    return {
        "bind/slots": bound,
        "bind/vector": bound.reshape(f, k * d),
        "bind/vector_geom": with_geom.reshape(f, k * (d + len(GEOMETRY))).astype(np.float32),
        "bind/geometry": geometry.reshape(f, k * len(GEOMETRY)).astype(np.float32),
        "bind/assignment": assignment,
        "bind/present": present,
    }


STAGE = Stage(
    name="bind",
    params=BindParams,
    reads=("describe/slots", "describe/valid", "describe/colour", "cluster/labels"),
    writes=(
        "bind/slots",
        "bind/vector",
        "bind/vector_geom",
        "bind/geometry",
        "bind/assignment",
        "bind/present",
    ),
    helpers=("stages.describe",),
    compute=compute,
    version="4",
    fit=fit,
    fit_reads=(
        "describe/slots",
        "describe/valid",
        "describe/colour",
        "describe/area",
        "cluster/labels",
        "frames/episode_index",
    ),
    select_fit_frames=select_fit_frames,
    doc="Hungarian binding of slots (feature + colour) to a reference demo's mean slots; fixed k*·D vector",
)
