"""`soft show attention`: the PNG from arrays, and the CLI over a real store."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.viz.attention import pca_rgb, render_attention_png

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def arrays(seed: int = 0, gh: int = 4, gw: int = 5, heads: int = 3):
    rng = np.random.default_rng(seed)
    n = gh * gw
    r = rng.random((n, n)).astype(np.float16)
    return {
        "frames/image": rng.integers(0, 256, (2, 56, 70, 3), dtype=np.uint8),
        "attend/cls_attn": rng.random((2, heads, n)).astype(np.float16),
        "attend/rollout": np.stack([r, r]),
        "attend/feats": rng.standard_normal((2, n, 16)).astype(np.float16),
        "attend/grid_shape": np.array([[gh, gw]] * 2, np.int16),
        "attend/artifact": np.zeros((2, n), bool),
    }


def test_png_has_a_panel_per_head(tmp_path) -> None:
    a = arrays(heads=5)
    out = render_attention_png(
        a["frames/image"][0],
        a["attend/cls_attn"][0],
        a["attend/rollout"][0],
        a["attend/feats"][0],
        (4, 5),
        None,
        tmp_path / "x.png",
    )
    with Image.open(out) as im:
        assert im.format == "PNG"
        assert im.size[0] > im.size[1]  # 5 head panels wide, 2 rows high


def test_cnn_arrays_without_attention_still_render(tmp_path) -> None:
    a = arrays()
    out = render_attention_png(
        a["frames/image"][0], None, None, a["attend/feats"][0], (4, 5), 3, tmp_path / "c.png"
    )
    assert out.stat().st_size > 0


def test_bad_patch_and_grid_are_refused(tmp_path) -> None:
    a = arrays()
    img, cls, ro, f = (
        a["frames/image"][0],
        a["attend/cls_attn"][0],
        a["attend/rollout"][0],
        a["attend/feats"][0],
    )
    with pytest.raises(ValueError, match="patch 20 outside the 4x5 grid"):
        render_attention_png(img, cls, ro, f, (4, 5), 20, tmp_path / "p.png")
    with pytest.raises(ValueError, match="grid 5x5"):
        render_attention_png(img, cls, ro, f, (5, 5), 0, tmp_path / "p.png")


def test_pca_rgb_is_in_unit_range() -> None:
    rgb = pca_rgb(np.random.default_rng(1).standard_normal((20, 8)), (4, 5))
    assert rgb.shape == (4, 5, 3) and rgb.min() >= 0 and rgb.max() <= 1


def test_cli_writes_the_png_and_names_bad_frames(registry, tmp_path, capsys) -> None:
    from fixtures_data import build_store

    store = tmp_path / "s.zarr"
    build_store("tiny", store, ["run.retention=all"])  # keeps the backbone tensors the figure shows
    out = tmp_path / "a.png"
    assert (
        main(
            ["show", "attention", "--store", str(store), "--frame", "1", "--patch", "1,2", "--out", str(out)]
        )
        == 0
    )
    assert out.is_file()
    assert main(["show", "attention", "--store", str(store), "--frame", "700"]) == 2
    assert "frame 700 outside store" in capsys.readouterr().err
    build_store("tiny", store, ["run.retention=compact"])  # drops attend/feats: the error names the fix
    assert main(["show", "attention", "--store", str(store), "--frame", "1"]) == 2
    assert "run.retention=all" in capsys.readouterr().err
