"""`soft show masks` and the contact sheet on a tiny real store built by the runner."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from PIL import Image

from pipeline.cli import main
from pipeline.engine.errors import ConfigError
from pipeline.viz.masks import (
    GAP,
    HEADER,
    LABEL_PANELS,
    StoreFrames,
    parse_frames,
    pick_frames,
    render_frames,
    write_report,
)

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone

SIZE = 56


@pytest.fixture(scope="module")
def store(tiny_store):
    return tiny_store


def label_arrays(store) -> list[str]:
    """The label panels' arrays present in `store`, in panel order."""
    g = zarr.open_group(str(store), mode="r")
    return [n for n, _ in LABEL_PANELS if n.split("/")[0] in g and n.split("/")[1] in g[n.split("/")[0]]]


def test_png_has_one_panel_per_stage_output_and_the_frame_first(store, tmp_path):
    labels = label_arrays(store)
    assert {"cluster/labels", "refine/masks", "odin/labels", "maskcut/labels"} <= set(labels)
    [png] = render_frames(StoreFrames(store), [7], tmp_path)
    rgb = np.asarray(Image.open(png).convert("RGB"))
    n = 1 + len(labels)
    assert rgb.shape == (HEADER + SIZE, n * SIZE + (n - 1) * GAP, 3)
    g = zarr.open_group(str(store), mode="r")
    np.testing.assert_array_equal(rgb[HEADER:, :SIZE], g["frames/image"][7])
    # an overlay panel: the frame dimmed, coloured where the stage found an object
    refine = g["refine/masks"][7]
    x = labels.index("refine/masks") + 1
    panel = rgb[HEADER:, x * (SIZE + GAP) : x * (SIZE + GAP) + SIZE].astype(np.int16)
    dimmed = (g["frames/image"][7].astype(np.float32) * 0.6).astype(np.int16)
    bg, fg = refine == 0, refine > 0
    if bg.any():
        assert np.abs(panel[bg] - dimmed[bg]).max() <= 1
    if fg.any():
        assert np.abs(panel[fg] - dimmed[fg]).mean() > 5


def test_report_lists_frames_of_every_episode(store, tmp_path):
    index = write_report(store, tmp_path / "rep", frames_per_episode=3)
    text = index.read_text()
    expected = pick_frames(0, 10, 3) + pick_frames(10, 20, 3)
    assert len(expected) == 6
    pngs = sorted(p.name for p in index.parent.glob("frame_*.png"))
    assert pngs == [f"frame_{f:06d}.png" for f in expected]
    for f in expected:
        assert f"src='frame_{f:06d}.png'" in text
    assert "episode 0" in text and "episode 1" in text
    # a second report with fewer frames replaces the first one's PNGs
    write_report(store, tmp_path / "rep", frames_per_episode=1)
    assert len(list(index.parent.glob("frame_*.png"))) == 2


def test_cli_show_masks_and_bad_frames(store, tmp_path, capsys):
    out = tmp_path / "m"
    assert main(["show", "masks", "--store", str(store), "--frames", "0,3-4", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "frame_000000.png",
        "frame_000003.png",
        "frame_000004.png",
    ]
    assert main(["show", "masks", "--store", str(store), "--frames", "25"]) == 2
    assert "outside store" in capsys.readouterr().err
    assert main(["show", "masks", "--store", str(tmp_path / "none.zarr"), "--frames", "0"]) == 2
    assert "no feature store" in capsys.readouterr().err


def test_a_disabled_stage_left_on_disk_gets_no_panel(registry, tmp_path):
    from fixtures_data import build_store

    store = tmp_path / "s.zarr"
    build_store("tiny", store)
    assert StoreFrames(store).has("odin/labels")
    build_store("tiny", store, ["odin.enabled=false"])
    assert (store / "odin").exists()  # the old group stays: the stage is only off
    frames = StoreFrames(store)
    assert not frames.has("odin/labels") and frames.has("refine/masks")
    [png] = render_frames(frames, [3], tmp_path / "out")
    n = 1 + len(label_arrays(store)) - 1  # every label panel but odin's
    assert np.asarray(Image.open(png)).shape[1] == n * SIZE + (n - 1) * GAP


def test_parse_frames():
    assert parse_frames("0,10, 20") == [0, 10, 20]
    assert parse_frames("3-5,1") == [1, 3, 4, 5]
    with pytest.raises(ConfigError, match="--frames"):
        parse_frames("a,b")
    mid = pick_frames(10, 20, 3)
    assert len(mid) == 3 and mid[0] == 10 and mid[-1] == 19 and 10 < mid[1] < 19
    assert pick_frames(0, 2, 5) == [0, 1]
