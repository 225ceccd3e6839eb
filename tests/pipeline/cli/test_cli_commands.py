"""Commands no test ran before: `soft eval-probe`, `soft data --out/--force`, `soft show report`, and the
contact sheet that `soft features` writes, each checked for what it writes."""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest
from cli_support import copy_store, features_argv, mark_group, read_store
from fixtures_data import FAST_STORE, RLB_CUP_HANDLE, make_rlbench_task, rlb_handles
from PIL import Image

from pipeline.viz.masks import ALPHA, GAP, HEADER, PALETTE

FAST = tuple(FAST_STORE)
SIZE = 56  # FAST_STORE's ingest.size; a 4 x 4 patch grid


# ---- the contact sheet ---------------------------------------------------------------------------------


def panels(png, n: int, size: int) -> list[np.ndarray]:
    """The n panels (size x size) of a contact-sheet PNG, after checking its size: n panels in a row
    with GAP pixels between them, under a HEADER-pixel caption strip."""
    rgb = np.asarray(Image.open(png).convert("RGB"))
    assert rgb.shape == (HEADER + size, n * size + (n - 1) * GAP, 3), png
    return [rgb[HEADER:, i * (size + GAP) : i * (size + GAP) + size].astype(np.int16) for i in range(n)]


def assert_overlay(panel: np.ndarray, image: np.ndarray, labels: np.ndarray) -> None:
    """Label 0: the frame dimmed to 60 %; label i > 0: blended with PALETTE[i - 1], weight ALPHA. Patch-grid
    labels cover the frame patch by patch."""
    rep = image.shape[0] // labels.shape[0]
    labels = np.repeat(np.repeat(labels.astype(np.int64), rep, 0), rep, 1)
    dimmed = image.astype(np.float32) * 0.6
    coloured = (1 - ALPHA) * dimmed + ALPHA * PALETTE[(labels - 1) % len(PALETTE)]
    want = np.where((labels > 0)[..., None], coloured, dimmed)
    assert np.abs(panel - want).max() <= 1
    if (labels > 0).any():  # drawn: far from the plain dimmed frame
        assert np.abs(panel - dimmed)[labels > 0].mean() > 10


def sheet_claims(index_html) -> tuple[int, int, list[int]]:
    """(frames, episodes) the index says the store has, and the frames it links, in order."""
    text = index_html.read_text()
    m = re.search(r"(\d+) frames, (\d+) episodes", text)
    linked = [int(f) for f in re.findall(r"<img src='frame_(\d+)\.png'", text)]
    return int(m.group(1)), int(m.group(2)), linked


def test_features_contact_sheet_draws_the_ground_truth(soft, tmp_path, monkeypatch):
    """An RLBench folder through ingest: the sheet shows each episode's first, middle and last frame
    next to its ground-truth masks (the cup and the distractor coloured, the table as it is, dimmed)."""
    monkeypatch.delenv("SOFT_DATASETS", raising=False)
    task = make_rlbench_task(tmp_path / "pick_up_cup", variations=1, episodes=2, frames=5)
    store = tmp_path / "rlb.zarr"
    sets = (f"dataset.root={task}", "ingest.size=none")
    r = soft(*features_argv("rlb_pickupcup", store, "--only", "ingest", sets=sets))
    assert r.code == 0, r.err
    index = store.with_name("rlb.zarr.report") / "index.html"
    assert f"contact sheet: {index}" in r.out.splitlines()
    n_frames, n_episodes, linked = sheet_claims(index)
    assert (n_frames, n_episodes) == (10, 2)
    assert linked == [0, 2, 4, 5, 7, 9]  # first, middle and last frame of each 5-frame episode
    assert sorted(p.name for p in index.parent.glob("*.png")) == [f"frame_{f:06d}.png" for f in linked]
    arrays = read_store(store, ["frames/image", "ground_truth/masks"])
    for f in linked:
        frame, gt = panels(index.parent / f"frame_{f:06d}.png", 2, 32)
        np.testing.assert_array_equal(frame, arrays["frames/image"][f])
        masks = arrays["ground_truth/masks"][f]
        e, k = divmod(f, 5)
        assert (masks == 1).sum() == (rlb_handles(e, k, (32, 32)) == RLB_CUP_HANDLE).sum() > 0
        assert_overlay(gt, arrays["frames/image"][f], masks)


def test_features_on_an_icechunk_store_writes_the_same_contact_sheet(soft, tmp_path, monkeypatch):
    """The sheet is read through the snapshot the run published: the same pictures as a directory
    store's, beside the .icechunk repository."""
    monkeypatch.delenv("SOFT_DATASETS", raising=False)
    task = make_rlbench_task(tmp_path / "pick_up_cup", variations=1, episodes=2, frames=5)
    sets = (f"dataset.root={task}", "ingest.size=none")
    sheets = {}
    for name in ("rlb.zarr", "rlb.icechunk"):
        store = tmp_path / name
        r = soft(*features_argv("rlb_pickupcup", store, "--only", "ingest", sets=sets))
        assert r.code == 0, r.err
        index = store.with_name(f"{name}.report") / "index.html"
        assert f"contact sheet: {index}" in r.out.splitlines()
        assert sheet_claims(index)[:2] == (10, 2)
        sheets[name] = {p.name: np.asarray(Image.open(p)) for p in sorted(index.parent.glob("*.png"))}
    assert sheets["rlb.icechunk"].keys() == sheets["rlb.zarr"].keys() and sheets["rlb.zarr"]
    for png, pixels in sheets["rlb.zarr"].items():
        np.testing.assert_array_equal(sheets["rlb.icechunk"][png], pixels, err_msg=png)


@pytest.mark.integration  # the tiny store is built with the embedded backbone
def test_features_on_an_up_to_date_store_writes_its_missing_contact_sheet(
    registry, soft, tiny_store, tmp_path
):
    store = copy_store(tiny_store, tmp_path / "s.zarr")
    r = soft(*features_argv("tiny", store, sets=FAST))
    assert r.code == 0, r.err
    assert all(chunks == 0 for _, chunks in r.table().values())  # nothing ran ...
    index = store.with_name("s.zarr.report") / "index.html"
    assert f"contact sheet: {index}" in r.out.splitlines()  # ... but there was no sheet yet
    n_frames, n_episodes, linked = sheet_claims(index)
    assert (n_frames, n_episodes) == (20, 2)
    assert linked == [0, 4, 9, 10, 14, 19]  # linspace(0, 9, 3) = 0, 4.5 (rounds to even), 9
    text = index.read_text()
    assert "episode 0" in text and "episode 1" in text
    # the CRF masks (captioned SOFT), the patch labels, the tracks, the two baselines; tiny has no ground truth
    order = ("refine/masks", "cluster/labels", "track/labels", "odin/labels", "maskcut/labels")
    assert "Panels: frame, SOFT, SOFT-patch, SOFT-track, ODIN, MaskCut." in text
    arrays = read_store(store, ["frames/image", *order])
    for f in linked:
        frame, *label_panels = panels(index.parent / f"frame_{f:06d}.png", 1 + len(order), SIZE)
        np.testing.assert_array_equal(frame, arrays["frames/image"][f])
        for name, panel in zip(order, label_panels, strict=True):
            assert_overlay(panel, arrays["frames/image"][f], arrays[name][f])
    assert (arrays["maskcut/labels"] == 0).any() and (arrays["cluster/labels"] > 0).any()  # both kinds drawn


@pytest.mark.integration  # the tiny store is built with the embedded backbone
def test_show_report(soft, tiny_store, tmp_path):
    store = copy_store(tiny_store, tmp_path / "s.zarr")
    r = soft("show", "report", "--store", store, "--frames-per-episode", "2")
    index = store.with_name("s.zarr.report") / "index.html"
    assert r.code == 0 and r.out.splitlines() == [str(index)]
    _, _, linked = sheet_claims(index)
    assert linked == [0, 9, 10, 19]
    assert sorted(p.name for p in index.parent.glob("*.png")) == [f"frame_{f:06d}.png" for f in linked]
    image = read_store(store, ["frames/image"])["frames/image"]
    for f in linked:
        np.testing.assert_array_equal(panels(index.parent / f"frame_{f:06d}.png", 6, SIZE)[0], image[f])

    out = tmp_path / "elsewhere"
    r = soft("show", "report", "--store", store, "--out", out, "--frames-per-episode", "1")
    assert r.out.splitlines() == [str(out / "index.html")]
    assert sheet_claims(out / "index.html")[2] == [0, 10]

    r = soft("show", "report", "--store", tmp_path / "none.zarr")
    assert r.code == 2 and r.err.startswith("error: ") and len(r.err.splitlines()) == 1


# ---- eval-probe ------------------------------------------------------------------------------------------


@pytest.mark.integration  # the tiny store is built with the embedded backbone
def test_eval_probe_on_an_up_to_date_store(registry, soft, tiny_store, tmp_path):
    store = copy_store(tiny_store, tmp_path / "s.zarr")
    sentinel = mark_group(store, "flat_cls")
    out = tmp_path / "eval"
    argv = ["eval-probe", "--dataset", "tiny", "--store", store, "--feature-sets", "flat_cls,flat_pool"]
    argv += ["--out", out, "--no-progress", *[x for s in FAST for x in ("--set", s)]]
    r = soft(*argv)
    assert r.code == 0, r.err
    assert sentinel.exists() and all(chunks == 0 for _, chunks in r.table().values())  # the store was current
    assert "tiny: 2 episodes, 2-fold by episode" in r.out
    assert r.out.splitlines()[-1] == f"wrote {out / 'probe.csv'}"
    with (out / "probe.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(x["feature_set"], x["target"]) for x in rows] == [
        (s, t) for s in ("state", "flat_cls", "flat_pool") for t in ("action", "action+state")
    ]
    vectors = read_store(store, ["flat_cls/vector", "flat_pool/vector"])
    dims = {x["feature_set"]: int(x["dims"]) for x in rows}
    assert dims == {
        "state": 3,
        "flat_cls": vectors["flat_cls/vector"].shape[1],
        "flat_pool": vectors["flat_pool/vector"].shape[1],
    }
    # The state row by hand. tiny: action_j = j + 10 e + f/2, state_j = -j - 10 e - f/4 (episode e, frame f).
    # Fitted on one episode, the ridge maps f/4 back exactly, so on the other it is off by the episode
    # offset, 10, in every dimension (to the ridge's shrinkage, < 0.1 %). The variance of each action
    # dimension over both episodes is 10^2/4 + var(f/2) = 25 + 8.25/4, so R^2 = 1 - 100 / 27.0625.
    r2 = {(x["feature_set"], x["target"]): float(x["value"]) for x in rows}
    assert r2[("state", "action")] == pytest.approx(1 - 100 / 27.0625, abs=0.01)
    assert r2[("state", "action+state")] == r2[("state", "action")]
    state_line = next(line.split() for line in r.out.splitlines() if line.startswith("state "))
    assert state_line == [
        "state",
        "3",
        f"{r2[('state', 'action')]:.3f}",
        f"{r2[('state', 'action+state')]:.3f}",
    ]

    r = soft(*[a if a != "flat_cls,flat_pool" else "flat_cls,nope" for a in argv])
    assert r.code == 2 and "nope" in r.err and len(r.err.splitlines()) == 1


# ---- soft data --out / --force ------------------------------------------------------------------------


def test_data_refuses_a_dataset_it_does_not_generate(registry, soft):
    r = soft("data", "--dataset", "tiny")
    assert r.code == 2
    [line] = r.err.splitlines()
    assert "'tiny'" in line and "kind 'lerobot', not generated here" in line and "shapestacks_sim" in line


def test_data_checks_its_set_items_before_generating(soft, tmp_path, monkeypatch):
    """`soft data --set` reads options as `soft features --set` does: typed, checked, one line of error."""
    monkeypatch.delenv("SOFT_DATASETS", raising=False)
    out = tmp_path / "stacks"
    for item, words in (("images=two", ("images", "'two'", "int")), ("imagez=2", ("imagez", "images, seed"))):
        r = soft("data", "--dataset", "shapestacks_sim", "--out", out, "--set", item)
        assert r.code == 2 and "Traceback" not in r.err
        [line] = r.err.splitlines()
        assert line.startswith("error: ") and all(w in line for w in words), line
    assert not out.exists() and not out.with_name("stacks.partial").exists()


@pytest.mark.integration  # MuJoCo renders
def test_data_out_reuses_refuses_and_force_replaces(soft, tmp_path, monkeypatch):
    monkeypatch.delenv("SOFT_DATASETS", raising=False)
    out = tmp_path / "stacks"

    def data(*extra):
        return soft("data", "--dataset", "shapestacks_sim", "--out", out, *extra)

    def marker():
        return json.loads((out / "soft_builtin.json").read_text())

    r = data("--set", "images=2")
    assert r.code == 0, r.err
    assert r.out.splitlines()[0] == f"shapestacks_sim: {out}"
    assert "episodes 1, frames 2" in r.out and str(out / "soft_ground_truth.zarr") in r.out
    assert marker()["options"] == {"images": 2, "seed": 0} and marker()["frames"] == 2
    assert (out / "contact_sheet.png").exists()
    mark = out / "meta" / "SENTINEL_test"
    mark.write_text("this copy of the dataset")

    r = data("--set", "images=2")  # the same options: reused as it is
    assert r.code == 0 and mark.exists() and marker()["frames"] == 2

    r = data("--set", "images=3")  # other options, no --force: refused, the first dataset kept
    assert r.code == 2
    [line] = r.err.splitlines()
    assert line.startswith(f"error: {out} holds shapestacks_sim with options {{'images': 2, 'seed': 0}}")
    assert "'images': 3" in line
    assert mark.exists() and marker()["options"] == {"images": 2, "seed": 0}
    assert not out.with_name("stacks.partial").exists()

    r = data("--set", "images=3", "--force")  # replaced
    assert r.code == 0, r.err
    assert "episodes 1, frames 3" in r.out
    assert not mark.exists() and marker()["options"] == {"images": 3, "seed": 0}
    from pipeline.sources import make_source

    src = make_source("lerobot", {"root": str(out)})
    assert src.scan().n_frames == 3
