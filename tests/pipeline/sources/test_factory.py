"""make_source / missing_data_message on the real registry entries."""

from __future__ import annotations

import pytest
from fixtures_data import make_lerobot_dataset, make_rlbench_task

from pipeline.engine.config import load_dataset
from pipeline.sources import SourceError, data_available, make_source, missing_data_message


@pytest.mark.parametrize("name", ["rlb_pickupcup", "rlb_putrubbishinbin"])
def test_rlb_entry_absent_says_what_to_do(name, monkeypatch):
    var = "SOFT_RLB_" + name.removeprefix("rlb_").upper()
    monkeypatch.delenv(var, raising=False)
    entry = load_dataset(name)
    assert entry.kind == "lerobot" and not data_available(entry.kind, entry.settings)
    msg = missing_data_message(name, entry)
    assert f"export {var}=" in msg and "meta/info.json" in msg
    assert "tools/dataset_generator.py" in msg and "dataset.root=/data/rlbench/" in msg
    assert "DATASET=sim_pickupcup" in msg
    with pytest.raises(SourceError, match=f"{var}, which is not set"):
        make_source(entry.kind, entry.settings, "raise")


def test_rlb_entry_present_reads(tmp_path, monkeypatch):
    root = make_lerobot_dataset(tmp_path / "cup", episodes=1, frames=3, size=(16, 16))
    monkeypatch.setenv("SOFT_RLB_PICKUPCUP", str(root))
    entry = load_dataset("rlb_pickupcup")
    assert data_available(entry.kind, entry.settings)
    src = make_source(entry.kind, entry.settings, "skip")
    assert src.scan().n_frames == 3 and src.read(0, 3)["image"].shape == (3, 16, 16, 3)


def test_rlb_entry_pointed_at_an_rlbench_task_folder(tmp_path, monkeypatch):
    root = make_rlbench_task(tmp_path / "pick_up_cup", variations=1, episodes=2, frames=3, size=(16, 16))
    monkeypatch.setenv("SOFT_RLB_PICKUPCUP", str(root))
    entry = load_dataset("rlb_pickupcup")
    assert data_available(entry.kind, entry.settings)
    src = make_source(entry.kind, entry.settings, "raise")
    assert src.describe()["kind"] == "rlbench" and src.scan().n_frames == 6
