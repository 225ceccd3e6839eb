"""Reusable builders of small, real demonstration datasets for tests and benchmarks.

Everything here writes files with the formats' own writers (lerobot's
``LeRobotDataset.create``, mcap's writers), so tests exercise the same bytes a
user's recorder produces. Frames are deterministic functions of (episode,
frame) so a reader's output can be checked against `expected_frame`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def expected_frame(episode: int, frame: int, size: tuple[int, int]) -> np.ndarray:
    """Smooth, compressible image (H,W,3) u8 that differs per episode and frame.

    Smooth gradients survive lossy video coding within a few grey levels, so a
    test can compare decoded frames to this with a tolerance and still tell
    frame k from frame k+1.
    """
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = (xx / max(w - 1, 1)) * 200 + 20
    g = (yy / max(h - 1, 1)) * 200 + 20
    b = np.full_like(r, 30 + (frame * 23 + episode * 71) % 190)
    img = np.stack([r, g, b], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def expected_action(episode: int, frame: int, dim: int = 4) -> np.ndarray:
    return (np.arange(dim, dtype=np.float32) + episode * 10 + frame * 0.5).astype(np.float32)


def expected_state(episode: int, frame: int, dim: int = 3) -> np.ndarray:
    return (-np.arange(dim, dtype=np.float32) - episode * 10 - frame * 0.25).astype(np.float32)


def make_lerobot_dataset(
    root: str | Path,
    episodes: int = 2,
    frames: int | list[int] = 8,
    size: tuple[int, int] = (32, 32),
    *,
    fps: int = 10,
    use_videos: bool = True,
    camera_key: str = "observation.images.front",
    extra_camera_key: str | None = None,
    action_dim: int = 4,
    state_dim: int = 3,
    repo_id: str = "test/soft_fixture",
    task: str = "pick up the cup",
    actions_override: dict[tuple[int, int], np.ndarray] | None = None,
    sizes: list[tuple[int, int]] | None = None,
) -> Path:
    """Write a LeRobot v3.0 dataset at ``root`` with lerobot's own writer; return root.

    ``frames`` is one length for every episode or a list of lengths. Images
    follow `expected_frame`, actions `expected_action`, states `expected_state`.
    ``actions_override[(ep, frame)]`` replaces one action (e.g. with NaN) to
    write bad data through the real writer. ``sizes`` gives each episode its
    own image size (mixed resolution; needs use_videos=False, the feature shape
    is the first size). Video uses libx264 (all-intra-ish GOP of 4) because
    every PyAV wheel decodes it quickly.
    """
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    lengths = [frames] * episodes if isinstance(frames, int) else list(frames)
    h, w = size
    vis = "video" if use_videos else "image"
    features: dict[str, dict] = {
        camera_key: {"dtype": vis, "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
    }
    if extra_camera_key:
        features[extra_camera_key] = dict(features[camera_key])
    enc = RGBEncoderConfig(vcodec="h264", g=4, crf=18, preset="ultrafast")
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=root, use_videos=use_videos, rgb_encoder=enc
    )
    overrides = actions_override or {}
    for ep, n in enumerate(lengths):
        eh, ew = sizes[ep] if sizes else size
        for k in range(n):
            img = expected_frame(ep, k, (eh, ew))
            frame = {
                camera_key: img,
                "action": overrides.get((ep, k), expected_action(ep, k, action_dim)),
                "observation.state": expected_state(ep, k, state_dim),
                "task": task,
            }
            if extra_camera_key:
                frame[extra_camera_key] = 255 - img
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root
