"""The mw_hammer demonstrations as one robomimic-layout HDF5 file, written with h5py.

``<root>/mw_hammer.hdf5``, as robomimic documents it:

- ``data`` attrs: ``total`` (frames), ``env_args`` (JSON: env_name ``hammer-v3``, type, env_kwargs
  with ``control_freq`` 80, the frame rate);
- ``data/demo_<i>``: attrs ``num_samples``; ``actions`` (n, 4) f32; ``states`` (n, 4) f32;
  ``rewards`` (n,) (1 on the last, successful step); ``dones`` (n,) u8;
- ``data/demo_<i>/obs``: ``agentview_image`` (n, 224, 224, 3) u8, upright; ``hand_pos`` (n, 3) and
  ``gripper_open`` (n, 1), the state's two parts; ``agentview_segmentation_instance``
  (n, 224, 224, 1) i32, the GT ids (0 background, mw_hammer's names);
- ``mask/train`` and ``mask/valid``: every fifth demo is in valid, as robomimic's split_train_val
  keeps 10-20% out.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.builtin import mw_hammer, mw_hammer_files, writer

NAME = "mw_hammer_hdf5"
DEFAULTS = dict(mw_hammer.DEFAULTS)
FILE = "mw_hammer.hdf5"
CAMERA = "agentview"
VALID_EVERY = 5


def write_all(stage: Path, items, spec: writer.Spec, frames: int) -> dict:
    """All episodes into one file (written to a temp name, then renamed)."""
    import h5py

    tmp = stage / (FILE + ".tmp")
    names: list[str] = []
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, item in enumerate(items):
            name = f"demo_{i}"
            names.append(name)
            n = len(item.images)
            demo = data.create_group(name)
            demo.attrs["num_samples"] = n
            demo.create_dataset("actions", data=item.actions.astype(np.float32))
            demo.create_dataset("states", data=item.states.astype(np.float32))
            demo.create_dataset("rewards", data=(np.arange(n) == n - 1).astype(np.float64))
            demo.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.uint8))
            obs = demo.create_group("obs")
            obs.create_dataset(
                f"{CAMERA}_image",
                data=item.images,
                chunks=(1, *item.images.shape[1:]),
                compression="gzip",
                compression_opts=1,
            )
            obs.create_dataset("hand_pos", data=item.states[:, :3].astype(np.float32))
            obs.create_dataset("gripper_open", data=item.states[:, 3:4].astype(np.float32))
            obs.create_dataset(
                f"{CAMERA}_segmentation_instance",
                data=item.masks[..., None].astype(np.int32),
                chunks=(1, *item.masks.shape[1:], 1),
                compression="gzip",
                compression_opts=1,
            )
        data.attrs["total"] = frames
        data.attrs["env_args"] = json.dumps(
            {"env_name": mw_hammer.ENV_NAME, "type": 0, "env_kwargs": {"control_freq": mw_hammer.FPS}}
        )
        valid = [n for i, n in enumerate(names) if i % VALID_EVERY == VALID_EVERY - 1]
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array([n for n in names if n not in valid], dtype="S"))
        mask.create_dataset("valid", data=np.array(valid, dtype="S"))
    tmp.replace(stage / FILE)
    return {"file": FILE, "camera_key": f"obs/{CAMERA}_image"}


def generate(
    root: Path, *, seed: int = 0, episodes: int = 10, progress: bool = True, force: bool = False
) -> Path:
    """Simulate like mw_hammer (resumable cache), then write the robomimic file."""
    return mw_hammer_files.generate(
        NAME, root, write_all, seed=seed, episodes=episodes, progress=progress, force=force
    )
