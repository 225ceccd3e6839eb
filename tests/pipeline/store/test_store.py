"""The store's codec choice: lossless either way, and the smaller one for the data at hand."""

from __future__ import annotations

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from pipeline.store import compressors_for_data, create_frame_array


def _frames(noise: float) -> np.ndarray:
    """16 frames of a scene with a moving square: noise 0 is a simulator render (a textured static
    background), noise > 0 a camera (a smooth background, independent noise in every frame)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:96, :96]
    if noise == 0:
        scene = rng.integers(60, 200, (96, 96, 3)).astype(np.float32)
    else:
        scene = np.stack([xx * 2, yy * 2, (xx + yy)], -1).astype(np.float32)
    out = []
    for t in range(16):
        f = scene.copy()
        f[20 + t : 40 + t, 30:50] = (200, 30, 30)
        out.append(f + rng.normal(0, noise, f.shape))
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def test_repeated_frames_get_chunk_wide_zstd_and_noisy_ones_blosc():
    assert isinstance(compressors_for_data("uint8", _frames(0.0)), ZstdCodec)
    assert isinstance(compressors_for_data("uint8", _frames(3.0)), BloscCodec)
    tiny = _frames(0.0)[:1, :8, :8]
    assert isinstance(compressors_for_data("uint8", tiny), BloscCodec)  # too small to judge: the default


def test_the_chosen_codec_is_lossless_on_disk(tmp_path):
    for noise in (0.0, 3.0):
        frames = _frames(noise)
        root = tmp_path / f"s{noise}.zarr"
        arr = create_frame_array(root, "frames/image", 32, frames.shape[1:], 16, sample=frames)
        arr[:16] = frames
        arr[16:] = frames[::-1]
        back = zarr.open_group(str(root), mode="r")["frames/image"][...]
        np.testing.assert_array_equal(back, np.concatenate([frames, frames[::-1]]))
