from __future__ import annotations

import pytest

from pipeline.cli import main

pytestmark = pytest.mark.integration  # builds real stores with the embedded backbone


def test_unknown_dataset_exits_2_listing_known(registry, capsys):
    assert main(["features", "--dataset", "nope", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown dataset 'nope'") and "tiny" in err and "mw_hammer" in err


def test_unknown_key_exits_2(registry, capsys, tmp_path):
    code = main(
        ["features", "--dataset", "tiny", "--store", str(tmp_path / "s.zarr"), "--set", "cluster.kmax=3"]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "cluster.kmax" in err and "k_max" in err
    assert not (tmp_path / "s.zarr").exists()


def test_params_lists_stage_keys_with_help(capsys):
    assert main(["params", "cluster"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("[cluster]") and "k_max = 8" in out


def test_params_marks_execution_settings(capsys):
    assert main(["params", "attend"]) == 0
    out = capsys.readouterr().out
    assert "backbone.device" in out and "does not trigger a recompute" in out


def test_dry_run_prints_plan(registry, capsys, tmp_path):
    store = tmp_path / "s.zarr"
    assert main(["features", "--dataset", "tiny", "--store", str(store), "--dry-run", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "ingest" in out and "new" in out and "chunks" in out
    assert not store.exists()
