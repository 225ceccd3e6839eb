"""The mw_hammer demonstrations (same seed -> the same episodes) written in another file format.

Each format's module (mw_hammer_mcap, mw_hammer_hdf5, mw_hammer_replay, mw_hammer_bag) gives a
`write(stage, items, spec, frames)` that writes the episodes into the staging folder; the simulation, its
resumable cache, the contact sheet and the completion marker are shared here. The episodes are
frame for frame those of mw_hammer with the same seed, so each store's frames/ can be compared
with the LeRobot copy's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

from pipeline.builtin import mw_hammer, writer

# write(stage, items, spec, total frames) -> what the marker should add (topics, keys, file names)
FormatWriter = Callable[[Path, Iterator[writer.Item], writer.Spec, int], dict]


def generate(
    name: str,
    root: Path,
    write: FormatWriter,
    *,
    seed: int = 0,
    episodes: int = 10,
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Simulate like mw_hammer (resumable cache), then write the successful episodes with `write`."""
    from tqdm.auto import tqdm

    options = {"episodes": int(episodes), "seed": int(seed)}
    spec = mw_hammer.spec(options, generator=name)
    root, partial = writer.prepare(root, spec, force)
    if partial is None:
        return root
    sim: mw_hammer.Simulator | None = None

    def make_item(i: int) -> writer.Item:
        nonlocal sim
        sim = sim or mw_hammer.Simulator()
        return mw_hammer.rollout(sim, seed, i)

    t0 = time.perf_counter()
    try:
        paths, attempts = writer.simulate(
            partial, spec, make_item, int(episodes), 2 * int(episodes) + 10, progress
        )
    finally:
        if sim is not None:
            sim.close()
    t_sim = time.perf_counter() - t0
    t1 = time.perf_counter()
    stage = partial / "dataset"
    stage.mkdir(parents=True, exist_ok=True)
    sheet = writer.SheetSampler(len(paths))

    def items() -> Iterator[writer.Item]:
        for p in tqdm(paths, desc=f"{name}: write", unit="ep", disable=not progress):
            item = writer.load_item(p)
            sheet.add(item)
            yield item

    frames = sum(writer.item_lengths(paths))
    extra = write(stage, items(), spec, frames)
    sheet.write(
        stage / writer.CONTACT_SHEET, spec.gt_names, f"{name}: {len(paths)} episodes, {frames} frames"
    )
    marker = writer.completion_marker(spec, len(paths), frames, attempts, t_sim, time.perf_counter() - t1)
    marker.update(extra)
    return writer.finish(root, partial, stage, marker)
