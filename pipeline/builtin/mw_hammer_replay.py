"""The mw_hammer demonstrations as a diffusion_policy ReplayBuffer (zarr v2, as diffusion_policy
writes it with zarr 2).

``<root>/mw_hammer.zarr``: ``data/img`` (N, 224, 224, 3) u8, one frame per chunk; ``data/state``
(N, 4) and ``data/action`` (N, 4) f32; ``meta/episode_ends`` (E,) i64. The frame rate (80) is not
in the format; the registry entry gives it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.builtin import mw_hammer, mw_hammer_files, writer

NAME = "mw_hammer_replay"
DEFAULTS = dict(mw_hammer.DEFAULTS)
STORE = "mw_hammer.zarr"


def write_all(stage: Path, items, spec: writer.Spec, frames: int) -> dict:
    """The episodes appended to one store (written under a temp name, then renamed)."""
    import zarr

    tmp = stage / (STORE + ".tmp")
    root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
    h, w = spec.height, spec.width
    img = root.create_array("data/img", shape=(frames, h, w, 3), chunks=(1, h, w, 3), dtype="uint8")
    state = root.create_array("data/state", shape=(frames, len(spec.state_names)), dtype="float32")
    action = root.create_array("data/action", shape=(frames, len(spec.action_names)), dtype="float32")
    ends, offset = [], 0
    for item in items:
        n = len(item.images)
        img[offset : offset + n] = item.images
        state[offset : offset + n] = item.states
        action[offset : offset + n] = item.actions
        offset += n
        ends.append(offset)
    root.create_array("meta/episode_ends", data=np.asarray(ends, np.int64))
    tmp.replace(stage / STORE)
    return {"store": STORE, "keys": {"camera": "img", "state": "state", "action": "action"}}


def generate(
    root: Path, *, seed: int = 0, episodes: int = 10, progress: bool = True, force: bool = False
) -> Path:
    """Simulate like mw_hammer (resumable cache), then write the replay buffer."""
    return mw_hammer_files.generate(
        NAME, root, write_all, seed=seed, episodes=episodes, progress=progress, force=force
    )
