"""eval-seg on a tiny generated Shapestacks-like dataset with GT: pipeline run, scores, CSV, plot, CLI."""

from __future__ import annotations

import csv
from math import comb

import numpy as np
import pytest
import zarr
from fixtures_data import register_builtin
from PIL import Image

from pipeline.cli import main
from pipeline.core.errors import ConfigError
from pipeline.eval.seg import (
    BOUNDED,
    CRF_BASELINES,
    METHODS,
    METRICS,
    TRACKED,
    eval_frames,
    eval_seg,
    map_background,
    reference_frames,
    score_store,
    video_episodes,
)
from pipeline.eval.seg_calibration import crf_masks, maskcut_own_crf
from stages import refine

pytestmark = pytest.mark.integration

SETS = ["ingest.size=112", "run.chunk_frames=4", "background.n_reference=2"]
ROWS = [METHODS[0][0], TRACKED[0]] + [m for m, _ in METHODS[1:]] + [m for m, _, _ in CRF_BASELINES]


@pytest.fixture(scope="module")
def seg_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seg")
    register_builtin(tmp / "reg", "seg_shapes", "shapestacks_sim", tmp / "ds", images=6, seed=5)
    lines: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
        report = eval_seg(
            "seg_shapes",
            store=tmp / "s.zarr",
            frames=3,
            overrides=SETS,
            out_dir=tmp / "out",
            progress=False,
            echo=lines.append,
        )
        yield report, tmp, lines, mp


def _upsample(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Patch labels to pixels, one block per patch (the grids here divide the masks evenly)."""
    (gh, gw), (h, w) = labels.shape, shape
    if (gh, gw) == (h, w):
        return labels
    assert h % gh == 0 and w % gw == 0, (labels.shape, shape)
    return np.repeat(np.repeat(labels, h // gh, axis=0), w // gw, axis=1)


def _ari(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index by pair counting (Hubert & Arabie 1985), written out."""
    n = a.size
    pairs = sum(comb(int(((a == i) & (b == j)).sum()), 2) for i in np.unique(a) for j in np.unique(b))
    rows = sum(comb(int((a == i).sum()), 2) for i in np.unique(a))
    cols = sum(comb(int((b == j).sum()), 2) for j in np.unique(b))
    expected = rows * cols / comb(n, 2)
    top = (rows + cols) / 2
    return 1.0 if top == expected else (pairs - expected) / (top - expected)


def _best_iou(gt: np.ndarray, pred: np.ndarray, obj: int) -> float:
    """The best IoU of GT object `obj` with a whole predicted segment."""
    mask = gt == obj
    return max(((mask & (pred == j)).sum() / (mask | (pred == j)).sum()) for j in np.unique(pred))


def _fg_scores(gt: np.ndarray, pred: np.ndarray) -> tuple[list[float], list[float]]:
    """Per frame with foreground: (FG-ARI, FG-MSC), recomputed by hand."""
    ari, msc = [], []
    for g, p in zip(gt, pred):
        p = _upsample(p, g.shape)
        fg = g != 0
        if not fg.any():
            continue
        ari.append(_ari(g[fg], p[fg]))
        msc.append(np.mean([_best_iou(g, p, obj) for obj in np.unique(g[fg])]))
    return ari, msc


def test_hand_written_scores_agree_with_a_known_case():
    """The helpers above on a frame scored by hand: object 1 found exactly, object 2 cut in half."""
    gt = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 2, 2], [2, 2, 2, 2]])
    pred = np.array([[5, 1], [2, 3]])  # 2x2 patches of 2x2 pixels
    [ari], [msc] = _fg_scores(gt[None], pred[None])
    # 12 FG pixels, cells (1,1) (2,2) (2,3) of 4 each: index 3 * C(4,2) = 18, rows C(4,2) + C(8,2) = 34,
    # columns 3 * C(4,2) = 18, expected 34 * 18 / C(12,2) = 102/11: (18 - 102/11) / (26 - 102/11) = 12/23
    assert ari == pytest.approx(12 / 23)
    assert msc == pytest.approx((1.0 + 0.5) / 2)
    assert _ari(np.array([1, 1, 2, 2]), np.array([7, 7, 3, 3])) == 1.0  # a relabelling


def test_eval_frames_evenly_spaced():
    np.testing.assert_array_equal(eval_frames(10, 4), [0, 3, 6, 9])
    np.testing.assert_array_equal(eval_frames(3, 320), [0, 1, 2])
    with pytest.raises(ConfigError):
        eval_frames(10, 0)


def test_eval_frames_skip_reference_frames():
    np.testing.assert_array_equal(eval_frames(10, 4, exclude=[0, 3, 4]), [1, 5, 7, 9])
    np.testing.assert_array_equal(eval_frames(5, 320, exclude=[2]), [0, 1, 3, 4])
    with pytest.raises(ConfigError, match="reference frames"):
        eval_frames(3, 2, exclude=[0, 1, 2])


def test_background_ids_map_to_zero():
    gt = np.array([[0, 1, 5], [7, 5, 2]], np.uint8)
    np.testing.assert_array_equal(map_background(gt, [5, 7]), [[0, 1, 0], [0, 0, 2]])
    assert map_background(gt, []) is gt


def test_merge_ids_score_a_group_as_its_first_id():
    gt = np.array([[0, 1, 3], [4, 3, 2]], np.uint8)
    np.testing.assert_array_equal(map_background(gt, [], [(4, 3)]), [[0, 1, 4], [4, 4, 2]])
    np.testing.assert_array_equal(map_background(gt, [1], [(2, 3, 4)]), [[0, 0, 2], [2, 2, 2]])


def test_video_episodes_evenly_spaced_and_long_enough():
    starts, stops = np.array([0, 5, 6, 10, 20]), np.array([5, 6, 10, 20, 30])
    np.testing.assert_array_equal(video_episodes(starts, stops, 2), [0, 4])  # episode 1 has one frame
    np.testing.assert_array_equal(video_episodes(starts, stops, 9), [0, 2, 3, 4])
    assert video_episodes(starts[1:2], stops[1:2], 3).size == 0


def test_scores_match_metrics_on_the_store(seg_run):
    report, tmp, _, _ = seg_run
    refs = reference_frames(tmp / "s.zarr")
    assert refs.size == 2 and not set(refs) & set(report.frames)  # reference frames are never scored
    np.testing.assert_array_equal(report.frames, eval_frames(6, 3, refs))
    assert [s.method for s in report.scores if not s.calibration] == ROWS
    calibration = [s.method for s in report.scores if s.calibration]
    assert "SOFT oracle k + CRF" in calibration and "GT patches (patch)" in calibration
    assert calibration[-3:] == [
        "GT patches (patch)",
        "GT patches + CRF",
        "GT patches + CRF at MaskCut's scale",
    ]
    g = zarr.open_group(str(tmp / "s.zarr"), mode="r")
    gt = g["ground_truth/masks"].get_orthogonal_selection((report.frames,))
    assert (gt != 0).any(axis=(1, 2)).all()  # every scored frame has objects to score
    for s in report.scores[: len(METHODS) + 1]:
        if s.method == TRACKED[0]:
            continue
        pred = g[s.array].get_orthogonal_selection((report.frames,))
        ari, msc = _fg_scores(gt, pred)
        assert s.mean["fg_ari"] == pytest.approx(np.mean(ari)), s.method
        assert s.mean["fg_msc"] == pytest.approx(np.mean(msc)), s.method
    for s in report.scores:
        assert all(-1 <= s.mean[m] <= 1 for m in BOUNDED), s.method
        assert np.isnan(s.mean["fragmentation"]) or s.mean["fragmentation"] >= 1, s.method
    soft = report.scores[0]
    assert soft.mean["fg_msc"] > 0  # the CRF masks cover some shape


def test_crf_baselines_use_soft_crf_and_maskcut_its_own(seg_run):
    """ODIN and MaskCut through refine's CRF, and MaskCut once more through CutLER's own setting."""
    report, tmp, _, _ = seg_run
    g = zarr.open_group(str(tmp / "s.zarr"), mode="r")
    images = g["frames/image"].get_orthogonal_selection((report.frames,))
    gt = g["ground_truth/masks"].get_orthogonal_selection((report.frames,))
    soft_crf = refine.Params()
    rows = {s.method: s for s in report.scores}
    for method, name, own_crf in CRF_BASELINES:
        p = maskcut_own_crf(soft_crf, *images.shape[1:3]) if own_crf else soft_crf
        labels = g[name].get_orthogonal_selection((report.frames,)).astype(np.int64)
        ari, msc = _fg_scores(gt, crf_masks(images, labels, p))
        assert rows[method].mean["fg_ari"] == pytest.approx(np.mean(ari)), method
        assert rows[method].mean["fg_msc"] == pytest.approx(np.mean(msc)), method
    assert [own for _, _, own in CRF_BASELINES].count(True) == 1


def test_outputs_and_table(seg_run):
    report, tmp, lines, _ = seg_run
    rows = list(csv.DictReader((tmp / "out" / "seg.csv").open()))
    assert [r["method"] for r in rows if r["calibration"] == "0"] == ROWS
    assert [r["method"] for r in rows] == [s.method for s in report.scores]
    for r, s in zip(rows, report.scores):  # every row and metric, as the report has them (4 decimals)
        assert int(r["frames"]) == len(report.frames) and r["calibration"] == str(int(s.calibration))
        for m in METRICS:
            assert float(r[m]) == pytest.approx(s.mean[m], abs=1e-4, nan_ok=True), (s.method, m)
    with Image.open(tmp / "out" / "seg.png") as png:
        assert png.size == (840, 420)  # 7 x 3.5 in at 120 dpi
    text = "\n".join(lines)
    assert "FG-ARI" in text and "MaskCut" in text and "wall time" in text
    assert "object IoU" in text and "shape_1" in text  # per-object table, names from the GT sidecar
    assert "background, scene 0" in text and "of furniture patches" in text
    assert (tmp / "out" / "seg_background.png").stat().st_size > 1000
    objects = list(csv.DictReader((tmp / "out" / "seg_objects.csv").open()))
    soft = {int(r["object_id"]): r for r in objects if r["method"] == "SOFT"}
    assert {r["object"] for r in soft.values()} <= {f"shape_{k}" for k in range(1, 7)}
    # each object's mean best IoU over the scored frames that show it, recomputed by hand
    g = zarr.open_group(str(tmp / "s.zarr"), mode="r")
    gt = g["ground_truth/masks"].get_orthogonal_selection((report.frames,))
    pred = g["refine/masks"].get_orthogonal_selection((report.frames,))
    seen = {int(i) for i in np.unique(gt) if i != 0}
    assert set(soft) == seen
    for obj, r in soft.items():
        ious = [_best_iou(a, b, obj) for a, b in zip(gt, pred) if (a == obj).any()]
        assert int(r["frames"]) == len(ious)
        assert float(r["mean_best_iou"]) == pytest.approx(np.mean(ious), abs=1e-4), r["object"]


def test_cli_reuses_the_fresh_store(seg_run, capsys):
    _, tmp, _, mp = seg_run
    mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
    argv = ["eval-seg", "--dataset", "seg_shapes", "--store", str(tmp / "s.zarr"), "--frames", "2"]
    argv += ["--out", str(tmp / "cli"), "--no-progress", "--no-calibration", "--background-ids", "4"]
    argv += [a for s in SETS for a in ("--set", s)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "fresh" in out and "2 frames evenly spaced" in out and "reference frames excluded" in out
    assert "paper's Table I ARI is FG-ARI" in out
    rows = list(csv.DictReader((tmp / "cli" / "seg.csv").open()))
    assert [r["method"] for r in rows] == ROWS  # --no-calibration: no oracle rows
    # the first and last of the frames left after the reference frames, GT id 4 scored as background
    pool = sorted(set(range(6)) - set(reference_frames(tmp / "s.zarr").tolist()))
    frames = [pool[0], pool[-1]]
    assert {int(r["frames"]) for r in rows} == {2}
    g = zarr.open_group(str(tmp / "s.zarr"), mode="r")
    gt = g["ground_truth/masks"].get_orthogonal_selection((frames,))
    assert (gt == 4).any()  # so --background-ids changes what is scored
    pred = g["refine/masks"].get_orthogonal_selection((frames,))
    ari, msc = _fg_scores(np.where(gt == 4, 0, gt), pred)
    assert float(rows[0]["fg_ari"]) == pytest.approx(np.mean(ari), abs=1e-4)
    assert float(rows[0]["fg_msc"]) == pytest.approx(np.mean(msc), abs=1e-4)


def test_cli_scores_an_icechunk_store_as_its_directory_original(seg_run, capsys):
    """`soft import-zarr` of the scored store into a local .icechunk and onto moto's S3 server,
    then eval-seg --store on each: nothing recomputed, the same rows as the directory store."""
    from fixtures_data import moto_s3

    _, tmp, _, mp = seg_run
    mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
    with moto_s3(mp, tmp) as bucket:
        stores = {"s.zarr": str(tmp / "s.zarr"), "s.icechunk": str(tmp / "s.icechunk")}
        stores["s3"] = f"s3://{bucket}/stores/s"
        for name in ("s.icechunk", "s3"):
            assert main(["import-zarr", stores["s.zarr"], stores[name]]) == 0
        rows = {}
        for name, store in stores.items():
            argv = ["eval-seg", "--dataset", "seg_shapes", "--store", store, "--frames", "2"]
            argv += ["--out", str(tmp / f"cli_{name}"), "--no-progress", "--no-calibration"]
            argv += [a for s in SETS for a in ("--set", s)]
            capsys.readouterr()
            assert main(argv) == 0
            out = capsys.readouterr().out
            assert " new " not in out and "fresh" in out  # every stage current: nothing ran
            rows[name] = list(csv.DictReader((tmp / f"cli_{name}" / "seg.csv").open()))
        assert rows["s.icechunk"] == rows["s.zarr"] == rows["s3"] and rows["s.zarr"]
        assert (reference_frames(tmp / "s.icechunk") == reference_frames(tmp / "s.zarr")).all()
        assert (reference_frames(stores["s3"]) == reference_frames(tmp / "s.zarr")).all()


def test_store_without_ground_truth_is_refused(tmp_path, registry):
    from pipeline.engine.config import build_config
    from pipeline.engine.dataset_source import open_source
    from pipeline.engine.registry import all_stages
    from pipeline.engine.runner import run

    config = build_config("tiny", list(all_stages()), ["ingest.size=56", "background.enabled=false"])
    run(config, tmp_path / "t.zarr", open_source(config.dataset), progress=False, echo=lambda s: None)
    with pytest.raises(ConfigError, match="no ground-truth masks"):
        score_store(tmp_path / "t.zarr")
