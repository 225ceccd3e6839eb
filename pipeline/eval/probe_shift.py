"""`soft eval-probe --shift`: what each visual shift does to the bound slots a policy reads.

eval-bc measures success under a shift; this says where the slots break. The dataset's scripted
expert drives fresh scenes (by default those of eval-bc's first seed: base FRESH_BASE + offset),
and every `every` steps the same physical state is pictured unshifted and under each shift. The
shifts change only the picture (tests/pipeline/builtin/test_shifts.py), so every shifted frame
has an exact unshifted twin. Each picture goes through the store's own online walk up to bind.

Per shift it reports: the bound slots present per frame; how often a slot's presence agrees with
the twin; and per ground-truth object, over the frames where it is visible and bound in the twin,
the share where it sits in the twin's slot ("same slot": what the policy was trained to read),
and the share where no bound slot holds it ("lost"; out of view counts, as the camera shift can
turn an object out of the picture).

A slot can hold the right object and still tell the policy something else: a shift that lets
furniture into the object's segment moves its centroid and grows its area, which is what
`soft_where` reads. So per object, over the frames where it keeps the twin's slot, it also reports
how far that slot's centroid moved (in patches) and the median ratio of its area to the twin's,
and per shift the share of furniture patches (at least half furniture) inside any segment.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.engine.tables import aligned
from pipeline.eval.bc_rollout import RolloutEnv, Scene
from pipeline.eval.probe import object_slots

if TYPE_CHECKING:
    from pipeline.consumers.online import OnlineFeatures

NONE = "none"  # the unshifted condition's name in the report
BATCH = 8  # frames per online batch, as eval-bc's 8 environments in lockstep


@dataclass
class ShiftFrames:
    """Paired pictures: images[condition] (F, H, W, 3) and one mask set per condition (distractors
    and the camera change the ground truth too)."""

    images: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]


@dataclass(frozen=True)
class ShiftRow:
    shift: str
    frames: int
    slots_present: float  # bound slots present per frame
    presence_agrees: float  # share of (frame, slot) whose presence equals the unshifted twin's
    same_slot: dict[int, float]  # GT id -> share of its bound twin frames in the twin's slot
    lost: dict[int, float]  # GT id -> share of its bound twin frames in no slot (or out of view)
    furniture_in_segments: float = float("nan")  # share of furniture patches inside a segment
    moved: dict[int, float] = field(default_factory=dict)  # GT id -> mean centroid move, patches
    area_ratio: dict[int, float] = field(default_factory=dict)  # GT id -> median area / twin's


@dataclass
class SlotGeometry:
    """What the policy reads of each bound slot, per condition: centroid (F, k*, 2) in patches
    (NaN where the slot is missing), area (F, k*) in patches, and per frame the share of furniture
    patches inside a segment (F,)."""

    centroid: np.ndarray
    area: np.ndarray
    furniture_in_segments: np.ndarray


def slot_geometry(
    labels: np.ndarray, assignment: np.ndarray, n_slots: int, masks: np.ndarray, ids: Sequence[int]
) -> SlotGeometry:
    """The bound slots' centroid and area on the patch grid (bind's own `patch_geometry`), and the
    furniture let into segments: patches at least half outside every GT object (`ids`) that carry a
    cluster label. masks (F, H, W) with H, W multiples of the grid."""
    from stages.bind import patch_geometry

    f, gh, gw = labels.shape
    _, h, w = masks.shape
    geom = patch_geometry(labels, n_slots)  # (F, K, 7): centroid row, col, area, box; [0, 1] units
    picked = geom[np.arange(f)[:, None], np.maximum(assignment, 0)]
    missing = assignment < 0
    centroid = picked[..., :2] * np.array([gh, gw], np.float32)
    centroid[missing] = np.nan
    area = np.where(missing, np.nan, picked[..., 2] * gh * gw)
    objects = np.isin(masks, list(ids)).reshape(f, gh, h // gh, gw, w // gw).mean(axis=(2, 4))
    furniture = objects < 0.5
    inside = (furniture & (labels > 0)).sum(axis=(1, 2)) / np.maximum(1, furniture.sum(axis=(1, 2)))
    return SlotGeometry(centroid, area, inside.astype(np.float64))


def expert_frames(
    simulator: str,
    scenes: Sequence[Scene],
    shifts: Sequence[str],
    *,
    every: int,
    horizon: int,
    strength: float = 1.0,
    progress: Callable[[int], None] = lambda n: None,
) -> ShiftFrames:
    """Drive each scene with the scripted expert; every `every` steps picture the state unshifted and
    under each shift's draw for that scene (the draw eval-bc's shifted episode of the scene uses)."""
    env = RolloutEnv(simulator, horizon, strength)
    conditions = [NONE, *shifts]
    images: dict[str, list[np.ndarray]] = {c: [] for c in conditions}
    masks: dict[str, list[np.ndarray]] = {c: [] for c in conditions}
    try:
        for scene in scenes:
            env.reset(scene)
            draws = {s: env.shift_draw(scene, s) for s in shifts}
            shifter = env.shifter()
            for t in range(horizon):
                if t % every == 0:
                    for c in conditions:
                        shifter.apply(draws.get(c))
                        rgb, mask = env.observe_with_mask()
                        images[c].append(rgb)
                        masks[c].append(mask)
                    shifter.apply(None)
                _, _, over = env.step(env.expert_action())
                if over:
                    break
            progress(1)
    finally:
        env.close()
    return ShiftFrames(
        {c: np.stack(v) for c, v in images.items()}, {c: np.stack(v) for c, v in masks.items()}
    )


def bound_slots(online: OnlineFeatures, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(cluster labels (F, gh, gw), bind assignment (F, k*), describe's slot count) of the online walk."""
    labels, assign, n_slots = [], [], 0
    for i in range(0, len(images), BATCH):
        out = online.compute({"image": images[i : i + BATCH]})
        labels.append(out["cluster/labels"])
        assign.append(out["bind/assignment"])
        n_slots = out["describe/valid"].shape[1]
    return np.concatenate(labels), np.concatenate(assign), n_slots


def shift_rows(
    slots: dict[str, np.ndarray],
    assignment: dict[str, np.ndarray],
    ids: Sequence[int],
    geometry: dict[str, SlotGeometry] | None = None,
) -> list[ShiftRow]:
    """The report's rows from per-condition object slots ((F, n_ids): slot, -1 none, -2 not visible)
    and bind assignments ((F, k*), -1 missing), each condition against the unshifted one; with
    `geometry`, also how the slots an object kept moved and grew."""
    base_slots, base_present = slots[NONE], assignment[NONE] >= 0
    rows = []
    for c in slots:
        present = assignment[c] >= 0
        same, lost, moved, ratio = {}, {}, {}, {}
        for j, i in enumerate(ids):
            bound = base_slots[:, j] >= 0  # visible and bound in the unshifted twin
            n = max(1, int(bound.sum()))
            kept = bound & (slots[c][:, j] == base_slots[:, j])
            same[i] = float(kept.sum() / n)
            lost[i] = float((slots[c][bound, j] < 0).sum() / n)
            if geometry is not None:
                moved[i], ratio[i] = _kept_slot_change(geometry[c], geometry[NONE], kept, base_slots[:, j])
        rows.append(
            ShiftRow(
                c,
                len(present),
                float(present.sum(1).mean()),
                float((present == base_present).mean()),
                same,
                lost,
                float(geometry[c].furniture_in_segments.mean()) if geometry is not None else float("nan"),
                moved,
                ratio,
            )
        )
    return rows


def _kept_slot_change(
    shifted: SlotGeometry, twin: SlotGeometry, kept: np.ndarray, slot: np.ndarray
) -> tuple[float, float]:
    """(mean centroid distance in patches, median area ratio) of the slot an object kept, over the
    frames `kept` where it sits in the twin's bound slot `slot` (F,); NaN when there are none."""
    t = np.nonzero(kept)[0]
    if t.size == 0:
        return float("nan"), float("nan")
    b = slot[t]
    dist = np.linalg.norm(shifted.centroid[t, b] - twin.centroid[t, b], axis=1)
    return float(dist.mean()), float(np.median(shifted.area[t, b] / twin.area[t, b]))


def shift_table(rows: Sequence[ShiftRow], gt_names: dict[int, str]) -> str:
    ids = sorted(gt_names)
    head = ["shift", "frames", "slots present", "presence agrees"]
    head += [f"{gt_names[i]}: same slot / lost" for i in ids]
    body = [
        [
            r.shift,
            str(r.frames),
            f"{r.slots_present:.2f}",
            f"{100 * r.presence_agrees:.0f}%",
            *(f"{100 * r.same_slot[i]:.0f}% / {100 * r.lost[i]:.0f}%" for i in ids),
        ]
        for r in rows
    ]
    return "\n".join(aligned([head, *body]))


def geometry_table(rows: Sequence[ShiftRow], gt_names: dict[int, str]) -> str:
    """The second table: furniture let into segments, and per object how far the slot it kept moved
    (patches) and how its area changed against the twin (x)."""
    ids = sorted(gt_names)
    head = ["shift", "furniture in segments"] + [f"{gt_names[i]}: moved / area" for i in ids]
    body = [
        [
            r.shift,
            f"{100 * r.furniture_in_segments:.0f}%",
            *(f"{r.moved.get(i, np.nan):.2f} / {r.area_ratio.get(i, np.nan):.2f}x" for i in ids),
        ]
        for r in rows
    ]
    return "\n".join(aligned([head, *body]))


def write_shift_csv(rows: Sequence[ShiftRow], gt_names: dict[int, str], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                *("shift", "frames", "slots_present", "presence_agrees", "furniture_in_segments"),
                *("gt_id", "object", "same_slot", "lost", "moved_patches", "area_ratio"),
            ]
        )
        for r in rows:
            for i in sorted(gt_names):
                w.writerow(
                    [
                        *(r.shift, r.frames, f"{r.slots_present:.4f}", f"{r.presence_agrees:.4f}"),
                        f"{r.furniture_in_segments:.4f}",
                        *(i, gt_names[i], f"{r.same_slot[i]:.4f}", f"{r.lost[i]:.4f}"),
                        f"{r.moved.get(i, np.nan):.4f}",
                        f"{r.area_ratio.get(i, np.nan):.4f}",
                    ]
                )


def probe_shifts(
    store: Path | str,
    simulator: str,
    shifts: Sequence[str],
    gt_names: dict[int, str],
    scenes: Sequence[Scene],
    *,
    every: int,
    horizon: int,
    strength: float = 1.0,
    overrides: Sequence[str] = (),
    progress: bool = True,
) -> tuple[list[ShiftRow], float]:
    """The rows of the shift probe, and its wall seconds."""
    from tqdm.auto import tqdm

    from pipeline.consumers.online import OnlineFeatures

    t0 = time.perf_counter()
    online = OnlineFeatures(store, "bind/assignment", overrides=overrides)
    with tqdm(total=len(scenes), unit="scene", desc="shift probe: expert", disable=not progress) as bar:
        frames = expert_frames(
            simulator, scenes, shifts, every=every, horizon=horizon, strength=strength, progress=bar.update
        )
    ids = sorted(gt_names)
    slots, assignment, geometry = {}, {}, {}
    for c, images in tqdm(frames.images.items(), desc="shift probe: online", disable=not progress):
        labels, assignment[c], n_slots = bound_slots(online, images)
        slots[c] = object_slots(labels, assignment[c], n_slots, frames.masks[c], ids)
        geometry[c] = slot_geometry(labels, assignment[c], n_slots, frames.masks[c], ids)
    return shift_rows(slots, assignment, ids, geometry), time.perf_counter() - t0


def eval_probe_shifts(
    dataset: str,
    shifts: Sequence[str],
    *,
    store: Path | str | None = None,
    scenes: int = 8,
    every: int = 5,
    scene_offset: int = 0,
    strength: float = 1.0,
    overrides: Sequence[str] = (),
    out_dir: Path | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> list[ShiftRow]:
    """Bring `dataset`'s store up to date, probe its bound slots under `shifts`, print the table and
    write probe_shift.csv."""
    from pipeline.builtin.shifts import parse_shifts
    from pipeline.consumers.loader import FeatureStore
    from pipeline.core.errors import ConfigError
    from pipeline.engine.config import build_config
    from pipeline.engine.registry import all_stages
    from pipeline.eval.bc import default_horizon
    from pipeline.eval.bc_rollout import FRESH_BASE, simulator_for
    from pipeline.eval.common import dataset_gt_names, up_to_date_store
    from pipeline.eval.probe import EVAL_DIR

    shifts = parse_shifts(shifts)
    if scenes < 1 or every < 1:
        raise ConfigError(
            f"eval-probe --shift: --shift-scenes and --shift-every must be >= 1, got {scenes}, {every}"
        )
    config = build_config(dataset, list(all_stages()), list(overrides))
    simulator = simulator_for(config.dataset)  # a dataset without a simulator fails here, before any work
    store = up_to_date_store(config, store, progress=progress, echo=echo)  # generates a built-in dataset
    gt_names = dataset_gt_names(config)
    if not gt_names:
        raise ConfigError(f"eval-probe --shift: dataset {dataset} names no ground-truth objects to follow")
    fs = FeatureStore(store)
    horizon = default_horizon(fs.episode_to - fs.episode_from)
    online_overrides = [o for o in overrides if o.split(".", 1)[0].strip() in config.stage_params]
    picked = [Scene(FRESH_BASE + scene_offset, i) for i in range(scenes)]
    rows, seconds = probe_shifts(
        store,
        simulator,
        shifts,
        gt_names,
        picked,
        every=every,
        horizon=horizon,
        strength=strength,
        overrides=online_overrides,
        progress=progress,
    )
    out = out_dir or EVAL_DIR / dataset
    out.mkdir(parents=True, exist_ok=True)
    write_shift_csv(rows, gt_names, out / "probe_shift.csv")
    echo(
        f"eval-probe --shift {dataset}: {scenes} fresh scenes (base {FRESH_BASE + scene_offset}), the expert's "
        f"state every {every} steps, each pictured unshifted and under {', '.join(shifts)}"
    )
    echo(shift_table(rows, gt_names))
    echo("the slot each object kept, against the twin (centroid moved in patches, area ratio):")
    echo(geometry_table(rows, gt_names))
    echo(f"wall time {seconds:.1f} s; {out / 'probe_shift.csv'}")
    return rows
