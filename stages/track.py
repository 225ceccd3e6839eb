"""`track`: one id per physical object across an episode, and fragments that move together merged.

Every other stage sees one frame at a time, so a segment's label is only its rank by
area in that frame: the same cup is 2 in one frame and 3 in the next, and an arm
that the rollout cut in two stays two. A manipulation video says more than its
frames do. This stage links the segments of consecutive frames into tracks, as
video object segmentation links masks (DINO's label propagation matches features
between nearby frames; here whole segments are matched, since their slots are
already pooled):

- **Linking.** Within an episode, frame by frame, each segment is matched to the
  tracks seen in the last `window` frames by a Hungarian assignment on
  ``cos(slot, track slot) + overlap``: the slot is describe's mean feature, the
  track's slot a running mean of its segments', and `overlap` the IoU of
  the segment's patches with the track's last patches. A pair links only when the
  cosine reaches `min_similarity`; otherwise the segment starts a new track.
- **Co-motion.** Two tracks are one object when, over the frames they share (at
  least `merge_min_frames`), their patches touch in every frame, both move (their
  centroid paths are at least `merge_min_motion` of the image), and they move
  alike: the summed difference of their centroid steps is at most `merge_motion`
  of their mean path length. A wrist and a gripper, or two links of a rigid arm
  moving as one, merge; a hand passing an object that stays put does not, and
  nothing that never moves merges with its neighbour.
- **Moving bodies** (`join_moving`, with stage motion). Segment centroids are too noisy for
  co-motion to fire on real frames (docs/discovery.md), so a patch-level cue does it per
  frame: two segments that touch and both move there (stage motion's `motion/moving`, mean
  over the segment at least `moving_threshold`) are one body in that frame and share the id
  of the larger. A still object beside the hand keeps its own. An object the gripper carries
  moves with it, but it was apart from the gripper before the grasp: two tracks apart (not
  touching) in at least `apart_frames` frames and touching in another are two objects and never
  end in one body, not even through a third piece touching both (pairs join longest border
  first, and a join that would bring such a pair together is skipped). Pieces of one body either
  always touch or never do (a link and a finger), so they stay joinable. Frames without a cue (a moved camera, or
  a "video" of unrelated pictures) join nothing. Several slots of a frame can then share one id.

Track ids are 1..T per episode in order of first appearance; 0 is background or
a segment without a slot (beyond describe's K). The linking runs in `fit` over
every frame of the dataset (describe's slots, K x D floats a frame, and the patch
labels), because a track spans chunks; `compute` only looks its frames up.
``--set track.enabled=false`` leaves the per-frame pipeline of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage
import scipy.sparse.csgraph
from scipy.optimize import linear_sum_assignment

from pipeline.core.errors import ConfigError
from pipeline.core.stage import Arrays, FitContext, Stage, param
from stages.describe import geometry, slot_label_ids

EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class Params:
    enabled: bool = param(True, help="link segments into tracks over each episode (off: per-frame labels)")
    window: int = param(4, help="frames a track may go unseen and still be found again")
    min_similarity: float = param(0.6, help="least slot cosine for a segment to join a track")
    merge: bool = param(True, help="merge tracks that touch and move together (co-motion)")
    merge_min_frames: int = param(3, help="frames two tracks must share before co-motion can merge them")
    merge_motion: float = param(
        0.5, help="most summed centroid-step difference, as a fraction of the mean path, to merge"
    )
    merge_min_motion: float = param(0.05, help="least centroid path (fraction of the image) of each track")
    join_moving: bool = param(
        True,
        help="with stage motion on, segments that touch in a frame and both move there are one body "
        "in that frame (they share its track id)",
    )
    moving_threshold: float = param(
        0.5, help="least mean motion/moving over a segment's patches for join_moving to count it as moving"
    )
    apart_frames: int = param(
        4,
        help="two tracks apart (not touching) in at least this many frames and touching in another are "
        "two objects (a carried object and the hand), which join_moving never puts in one body (0: no such rule)",
    )

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ConfigError(f"track.window must be >= 1, got {self.window}")
        if not -1 <= self.min_similarity <= 1:
            raise ConfigError(f"track.min_similarity must be in [-1, 1], got {self.min_similarity}")
        if self.merge_min_frames < 2:
            raise ConfigError(f"track.merge_min_frames must be >= 2, got {self.merge_min_frames}")
        if self.merge_motion < 0 or self.merge_min_motion < 0:
            raise ConfigError("track.merge_motion and track.merge_min_motion must be >= 0")
        if not 0 < self.moving_threshold <= 1:
            raise ConfigError(f"track.moving_threshold must be in (0, 1], got {self.moving_threshold}")
        if self.apart_frames < 0:
            raise ConfigError(f"track.apart_frames must be >= 0, got {self.apart_frames}")


# --- linking ----------------------------------------------------------------------------------


@dataclass
class Track:
    slot: np.ndarray  # running mean of unit slots
    patches: np.ndarray  # (gh, gw) bool, last seen
    last: int  # frame (within the episode) last seen
    n: int = 1
    frames: dict[int, int] = field(default_factory=dict)  # frame -> label id in that frame
    slots: dict[int, int] = field(default_factory=dict)  # frame -> slot index in that frame


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def link_episode(
    slots: np.ndarray, valid: np.ndarray, labels: np.ndarray, p: Params
) -> tuple[list[Track], list[np.ndarray]]:
    """Tracks of one episode: slots (T, K, D), valid (T, K), patch labels (T, gh, gw).

    Returns the tracks and, per frame, the label id of each of its slots (describe's order).
    """
    tracks: list[Track] = []
    slot_ids = []
    for t in range(labels.shape[0]):
        ids = slot_label_ids(labels[t], slots.shape[1])[: int(valid[t].sum())]
        slot_ids.append(ids)
        if ids.size == 0:
            continue
        x = _unit(slots[t, : ids.size])
        masks = [labels[t] == j for j in ids]
        live = [i for i, tr in enumerate(tracks) if t - tr.last <= p.window]
        taken: set[int] = set()
        if live:
            sim = x @ np.stack([_unit(tracks[i].slot) for i in live]).T
            over = np.array([[_iou(m, tracks[i].patches) for i in live] for m in masks])
            rows, cols = linear_sum_assignment(-(sim + over))
            for r, c in zip(rows, cols):
                if sim[r, c] >= p.min_similarity:
                    tr = tracks[live[c]]
                    tr.slot = tr.slot + (x[r] - tr.slot) / (tr.n + 1)
                    tr.n += 1
                    tr.patches, tr.last = masks[r], t
                    tr.frames[t], tr.slots[t] = int(ids[r]), int(r)
                    taken.add(r)
        for r in range(ids.size):
            if r not in taken:
                tracks.append(Track(x[r].copy(), masks[r], t, frames={t: int(ids[r])}, slots={t: r}))
    return tracks, slot_ids


def co_moving(a: Track, b: Track, labels: np.ndarray, contact: list[np.ndarray], p: Params) -> bool:
    """Whether tracks a and b touch in every frame they share and move alike (module doc)."""
    shared = sorted(set(a.frames) & set(b.frames))
    if len(shared) < p.merge_min_frames:
        return False
    ca, cb = [], []
    for t in shared:
        if not contact[t][a.slots[t], b.slots[t]]:
            return False  # they separate in this frame: two objects
        ca.append(geometry(labels[t], [a.frames[t]])[0][0])
        cb.append(geometry(labels[t], [b.frames[t]])[0][0])
    da, db = np.diff(np.array(ca), axis=0), np.diff(np.array(cb), axis=0)
    path_a, path_b = np.linalg.norm(da, axis=1).sum(), np.linalg.norm(db, axis=1).sum()
    if min(path_a, path_b) < p.merge_min_motion:
        return False
    return float(np.linalg.norm(da - db, axis=1).sum()) <= p.merge_motion * 0.5 * (path_a + path_b)


def merge_groups(tracks: list[Track], labels: np.ndarray, contact: list[np.ndarray], p: Params) -> np.ndarray:
    """(len(tracks),) group of each track after co-motion merging: connected components of co-moving pairs."""
    n = len(tracks)
    joined = np.eye(n, dtype=bool)
    if p.merge:
        for i in range(n):
            for j in range(i + 1, n):
                joined[i, j] = co_moving(tracks[i], tracks[j], labels, contact, p)
    _, group = scipy.sparse.csgraph.connected_components(joined, directed=False)
    return group


def contacts(label_map: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(n, n) int: how many patches of each segment of a frame border the other (8-connected on
    the patch grid); > 0 where two segments touch."""
    masks = [label_map == j for j in ids]
    near = [scipy.ndimage.binary_dilation(m, structure=EIGHT) for m in masks]
    out = np.array([[int((near[i] & masks[j]).sum()) for j in range(len(ids))] for i in range(len(ids))])
    out = out.reshape(len(ids), len(ids))
    np.fill_diagonal(out, 0)
    return out + out.T


def moving_bodies(
    label_map: np.ndarray,
    ids: np.ndarray,
    moving: np.ndarray,
    threshold: float,
    contact: np.ndarray | None = None,
    apart: np.ndarray | None = None,
) -> np.ndarray:
    """(len(ids),) index of the slot that stands for each slot's body in one frame: segments that
    touch (8-connected on the patch grid) and both move (mean `moving` over their patches at least
    `threshold`) are one body, represented by its largest segment. A frame without a cue (NaN)
    joins nothing. Pairs `apart` marks (two objects: `two_objects`) never end in one body: touching
    pairs join longest border first, and a join that would put such a pair in one body is skipped,
    so a carried object does not reach the arm through a piece touching both.

    A rigid arm's links and its gripper move together in every frame, while what the gripper only
    passes stays still; so in one frame, touching and moving is what a body's pieces share and two
    objects do not, except an object the gripper carries, which was apart from it before the grasp.
    """
    n = ids.size
    rep = np.arange(n)
    m = np.asarray(moving, dtype=np.float64).reshape(label_map.shape)
    if n < 2 or np.isnan(m).all():
        return rep
    masks = [label_map == j for j in ids]
    area = np.array([mk.sum() for mk in masks])
    moves = np.array([m[mk].mean() >= threshold if mk.any() else False for mk in masks])
    contact = contacts(label_map, ids) if contact is None else contact
    apart = np.zeros((n, n), dtype=bool) if apart is None else apart
    body = np.arange(n)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if contact[i, j] and moves[i] and moves[j]]
    for i, j in sorted(pairs, key=lambda ij: (-contact[ij], ij)):
        a, b = body == body[i], body == body[j]
        if body[i] != body[j] and not apart[np.ix_(a, b)].any():
            body[b] = body[i]
    for c in np.unique(body):
        members = np.flatnonzero(body == c)
        rep[members] = members[np.argmax(area[members])]
    return rep


def slot_tracks(tracks: list[Track], n_slots: list[int]) -> list[np.ndarray]:
    """Per frame, the track of each of its slots (every slot starts a track or joins one)."""
    out = [np.zeros(n, dtype=np.int64) for n in n_slots]
    for i, tr in enumerate(tracks):
        for t, s in tr.slots.items():
            out[t][s] = i
    return out


def contact_counts(
    track_of: list[np.ndarray], contact: list[np.ndarray], n: int
) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) int twice: in how many frames each pair of the n tracks was present and apart (not
    touching), and in how many it touched. A frame holds each track at most once."""
    apart, touched = np.zeros((n, n), dtype=np.int64), np.zeros((n, n), dtype=np.int64)
    for of, c in zip(track_of, contact):
        i, j = np.triu_indices(of.size, 1)
        touch = c[i, j] > 0
        np.add.at(touched, (of[i[touch]], of[j[touch]]), 1)
        np.add.at(apart, (of[i[~touch]], of[j[~touch]]), 1)
    return apart + apart.T, touched + touched.T


def two_objects(track_of: list[np.ndarray], contact: list[np.ndarray], n: int, p: Params) -> np.ndarray:
    """(n, n) bool: pairs of tracks that came apart and together over the episode, apart in at least
    `apart_frames` frames and touching in another: a carried object and the hand. Pieces of one body
    either always touch (neighbours) or never do (a link and a finger), so neither is marked."""
    apart, touched = contact_counts(track_of, contact, n)
    if not p.apart_frames:
        return np.zeros(apart.shape, dtype=bool)
    return (apart >= p.apart_frames) & (touched > 0)


def episode_track_ids(
    slots: np.ndarray, valid: np.ndarray, labels: np.ndarray, p: Params, moving: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """(T, K) int16 track id (1.. in order of first appearance, 0 = no slot) of each slot of an episode,
    and how many tracks co-motion merged into another. With `moving` (T, gh·gw) from stage motion and
    `join_moving`, a frame's touching moving segments share the id of the largest (`moving_bodies`)."""
    tracks, slot_ids = link_episode(slots, valid, labels, p)
    contact = [contacts(labels[t], ids) for t, ids in enumerate(slot_ids)]
    track_of = slot_tracks(tracks, [ids.size for ids in slot_ids])
    groups = merge_groups(tracks, labels, contact, p)
    first = {}
    for g in groups:  # tracks are in order of first appearance, so their roots are too
        first.setdefault(int(g), len(first) + 1)
    track_id = np.array([first[int(g)] for g in groups], dtype=np.int16)
    out = np.zeros(valid.shape, dtype=np.int16)
    for t, of in enumerate(track_of):
        out[t, : of.size] = track_id[of]
    if moving is not None and p.join_moving:
        separate = two_objects(track_of, contact, len(tracks), p)
        for t, ids in enumerate(slot_ids):
            apart = separate[np.ix_(track_of[t], track_of[t])]
            rep = moving_bodies(labels[t], ids, moving[t], p.moving_threshold, contact[t], apart)
            out[t, : ids.size] = out[t, rep]
    return out, len(tracks) - len(first)


# --- stage ------------------------------------------------------------------------------------


def select_fit_frames(p: Params, ctx: FitContext) -> np.ndarray:
    """Every frame: a track spans the whole episode, across chunks."""
    return np.arange(ctx.n_frames, dtype=np.int64)


def frame_keys(episodes: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """One sortable int64 key per (episode, frame index): how compute finds its rows in the fit table."""
    return np.asarray(episodes, dtype=np.int64) * (1 << 32) + np.asarray(frames, dtype=np.int64)


def fit(p: Params, inputs: Arrays) -> dict[str, np.ndarray]:
    episodes = np.asarray(inputs["frames/episode_index"])
    frames = np.asarray(inputs["frames/frame_index"])
    valid = np.asarray(inputs["describe/valid"], dtype=bool)
    slots = np.asarray(inputs["describe/slots"])
    labels = np.asarray(inputs["cluster/labels"])
    moving = inputs.get("motion/moving")
    ids = np.zeros(valid.shape, dtype=np.int16)
    merged = 0
    for e in np.unique(episodes):
        rows = np.flatnonzero(episodes == e)
        rows = rows[np.argsort(frames[rows], kind="stable")]
        ep_moving = None if moving is None else np.asarray(moving[rows], dtype=np.float32)
        ids[rows], n = episode_track_ids(slots[rows], valid[rows], labels[rows], p, ep_moving)
        merged += n
    return {"keys": frame_keys(episodes, frames), "ids": ids, "merged": np.array([merged], np.int64)}


def compute(p: Params, inputs: Arrays, state: Arrays) -> dict[str, np.ndarray]:
    labels = np.asarray(inputs["cluster/labels"])
    keys = np.asarray(state["keys"])
    order = np.argsort(keys, kind="stable")
    want = frame_keys(inputs["frames/episode_index"], inputs["frames/frame_index"])
    at = np.searchsorted(keys, want, sorter=order)
    found = (at < keys.size) & (keys[order[np.minimum(at, keys.size - 1)]] == want)
    if not found.all():
        i = int(np.flatnonzero(~found)[0])
        raise ValueError(
            f"track: episode {int(inputs['frames/episode_index'][i])} frame "
            f"{int(inputs['frames/frame_index'][i])} is not in the fit; rerun the stage"
        )
    ids = np.asarray(state["ids"])[order[at]]
    out = np.zeros(labels.shape, dtype=np.int16)
    for i in range(labels.shape[0]):
        sids = slot_label_ids(labels[i], ids.shape[1])
        for s, j in enumerate(sids):
            out[i][labels[i] == j] = ids[i, s]
    return {"track/ids": ids, "track/labels": out}


def tracked_masks(masks: np.ndarray, cluster_labels: np.ndarray, track_labels: np.ndarray) -> np.ndarray:
    """Pixel masks (F, H, W) with each cluster label replaced by its track id (int16).

    refine's CRF keeps cluster ids; track/labels says, patch by patch, which track each
    cluster joined, so the pair gives the per-frame map from one to the other.
    """
    out = np.zeros(masks.shape, dtype=np.int16)
    for i in range(masks.shape[0]):
        c = np.asarray(cluster_labels[i], dtype=np.int64).reshape(-1)
        t = np.asarray(track_labels[i], dtype=np.int64).reshape(-1)
        lut = np.zeros(max(int(c.max(initial=0)), int(masks[i].max(initial=0))) + 1, dtype=np.int16)
        lut[c] = t
        out[i] = lut[np.asarray(masks[i], dtype=np.int64)]
    return out


def describe_enabled(config: object) -> bool:
    """Tracks link describe's slots: no slots, no tracks."""
    return getattr(config.params("describe"), "enabled", True)  # type: ignore[attr-defined]


def summary(arrays: Arrays) -> str:
    ids = np.asarray(arrays["track/fit/ids"])
    keys = np.asarray(arrays["track/fit/keys"])
    episodes = keys >> 32
    per_episode = [int(ids[episodes == e].max(initial=0)) for e in np.unique(episodes)]
    merged = int(np.asarray(arrays.get("track/fit/merged", np.zeros(1))).reshape(-1)[0])
    return (
        f"{sum(per_episode)} tracks over {len(per_episode)} episodes "
        f"(median {np.median(per_episode) if per_episode else 0:.0f} per episode), "
        f"{merged} merged into another by co-motion"
    )


STAGE = Stage(
    name="track",
    params=Params,
    reads=("cluster/labels", "frames/episode_index", "frames/frame_index"),
    optional_reads=("motion/moving",),
    writes=("track/ids", "track/labels"),
    compute=compute,
    fit=fit,
    fit_reads=(
        "describe/slots",
        "describe/valid",
        "cluster/labels",
        "frames/episode_index",
        "frames/frame_index",
        "motion/moving",
    ),
    select_fit_frames=select_fit_frames,
    enabled=describe_enabled,
    summary=summary,
    summary_reads=("track/fit/ids", "track/fit/keys", "track/fit/merged"),
    helpers=("stages.describe",),
    doc="Segments linked across each episode's frames (slot cosine + overlap), co-moving fragments merged.",
)
