"""eval-seg on a tiny generated Shapestacks-like dataset with GT: pipeline run, scores, CSV, plot, CLI."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import zarr
from fixtures_data import register_builtin

from pipeline.cli import main
from pipeline.engine.errors import ConfigError
from pipeline.eval.metrics import frame_scores
from pipeline.eval.seg import (
    BOUNDED,
    CRF_BASELINES,
    METHODS,
    TRACKED,
    eval_frames,
    eval_seg,
    map_background,
    reference_frames,
    score_store,
    video_episodes,
)

pytestmark = pytest.mark.integration

SETS = ["ingest.size=112", "run.chunk_frames=4", "background.n_reference=2"]
ROWS = [METHODS[0][0], TRACKED[0]] + [m for m, _ in METHODS[1:]] + [m for m, _ in CRF_BASELINES]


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
    g = zarr.open_group(str(tmp / "s.zarr"), mode="r")
    gt = g["ground_truth/masks"].get_orthogonal_selection((report.frames,))
    for s in report.scores[: len(METHODS) + 1]:
        if s.method == TRACKED[0]:
            continue
        pred = g[s.array].get_orthogonal_selection((report.frames,))
        expect = np.nanmean([frame_scores(a, b)["fg_ari"] for a, b in zip(gt, pred)])
        assert s.mean["fg_ari"] == pytest.approx(expect)
    for s in report.scores:
        assert all(-1 <= s.mean[m] <= 1 for m in BOUNDED), s.method
        assert np.isnan(s.mean["fragmentation"]) or s.mean["fragmentation"] >= 1, s.method
    soft = report.scores[0]
    assert soft.mean["fg_msc"] > 0  # the CRF masks cover some shape


def test_outputs_and_table(seg_run):
    report, tmp, lines, _ = seg_run
    rows = list(csv.DictReader((tmp / "out" / "seg.csv").open()))
    assert [r["method"] for r in rows if r["calibration"] == "0"] == ROWS
    assert float(rows[0]["fg_ari"]) == pytest.approx(report.scores[0].mean["fg_ari"], abs=1e-4)
    assert (tmp / "out" / "seg.png").stat().st_size > 1000
    text = "\n".join(lines)
    assert "FG-ARI" in text and "MaskCut" in text and "wall time" in text
    assert "object IoU" in text and "shape_1" in text  # per-object table, names from the GT sidecar
    assert "background, scene 0" in text and "of furniture patches" in text
    assert (tmp / "out" / "seg_background.png").stat().st_size > 1000
    objects = list(csv.DictReader((tmp / "out" / "seg_objects.csv").open()))
    soft = [r for r in objects if r["method"] == "SOFT"]
    assert soft and all(0 <= float(r["mean_best_iou"]) <= 1 for r in soft)
    assert {r["object"] for r in soft} <= {f"shape_{k}" for k in range(1, 7)}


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
    assert (tmp / "cli" / "seg.csv").exists()


def test_store_without_ground_truth_is_refused(tmp_path, registry):
    from pipeline.engine.config import build_config
    from pipeline.engine.dataset_source import open_source
    from pipeline.engine.registry import all_stages
    from pipeline.engine.runner import run

    config = build_config("tiny", list(all_stages()), ["ingest.size=56", "background.enabled=false"])
    run(config, tmp_path / "t.zarr", open_source(config.dataset), progress=False, echo=lambda s: None)
    with pytest.raises(ConfigError, match="no ground-truth masks"):
        score_store(tmp_path / "t.zarr")
