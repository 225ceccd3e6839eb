from __future__ import annotations

import re
from dataclasses import dataclass

import pytest

from pipeline.cli import main
from pipeline.core.stage import param
from pipeline.engine.config import ConfigError, build_config, fingerprint_params, known_datasets, parse_value
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.sources.base import SourceError, select_episodes


def test_unknown_dataset_lists_known(registry):
    with pytest.raises(ConfigError) as e:
        build_config("nope", list(all_stages()))
    assert "unknown dataset 'nope'" in str(e.value)
    assert "tiny" in str(e.value)


def test_registry_includes_extra_dirs(registry):
    registry("other", 'kind = "lerobot"\nroot = "/x"\n')
    assert {"tiny", "other"} <= set(known_datasets())


def test_invalid_kind_names_file(registry):
    f = registry("bad", 'kind = "csv"\n')
    with pytest.raises(ConfigError, match=str(f)):
        build_config("bad", list(all_stages()))


def test_override_sets_stage_param(registry):
    cfg = build_config("tiny", list(all_stages()), ["ingest.size=64", "ingest.policy=center_crop"])
    assert cfg.params("ingest").size == 64
    assert cfg.params("ingest").policy == "center_crop"
    assert cfg.to_dict()["stages"]["ingest"]["size"] == 64


def test_optional_int_accepts_none(registry):
    assert build_config("tiny", list(all_stages()), ["ingest.size=none"]).params("ingest").size is None


def test_unknown_key_lists_valid_keys(registry):
    with pytest.raises(ConfigError) as e:
        build_config("tiny", list(all_stages()), ["ingest.sise=3"])
    msg = str(e.value)
    assert "ingest.sise" in msg and "size" in msg and "policy" in msg


def test_unknown_section_lists_sections(registry):
    with pytest.raises(ConfigError, match="unknown section 'nosuch'.*ingest"):
        build_config("tiny", list(all_stages()), ["nosuch.x=1"])


def test_wrong_type_names_key_value_and_type(registry):
    with pytest.raises(ConfigError) as e:
        build_config("tiny", list(all_stages()), ["run.chunk_frames=many"])
    assert "run.chunk_frames" in str(e.value) and "'many'" in str(e.value) and "int" in str(e.value)


def test_literal_choices_listed(registry):
    with pytest.raises(ConfigError, match="resize, center_crop, pad"):
        build_config("tiny", list(all_stages()), ["ingest.policy=stretch"])


def test_post_init_validation_is_a_config_error(registry):
    with pytest.raises(ConfigError, match="ingest.size=2"):
        build_config("tiny", list(all_stages()), ["ingest.size=2"])


def test_dataset_overrides_are_source_settings_for_file_sources(registry):
    cfg = build_config("tiny", list(all_stages()), ["dataset.root=/elsewhere", "dataset.camera_key=cam"])
    assert cfg.dataset.settings["root"] == "/elsewhere" and cfg.dataset.settings["camera_key"] == "cam"


def test_dataset_overrides_are_generation_options_for_builtin(registry):
    registry("gen", 'kind = "builtin"\ngenerator = "mw_hammer"\nroot = "data/x"\n[options]\nepisodes = 10\n')
    cfg = build_config("gen", list(all_stages()), ["episodes=3", "dataset.seed=7", "dataset.root=/y"])
    assert cfg.dataset.options == {"episodes": 3, "seed": 7}
    assert cfg.dataset.settings["root"] == "/y"


def test_missing_equals_sign(registry):
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        build_config("tiny", list(all_stages()), ["ingest.size"])


def test_parse_value_types():
    assert parse_value("true", bool, "k") is True
    assert parse_value("off", bool, "k") is False
    assert parse_value("1,2", tuple[int, ...], "k") == (1, 2)
    assert parse_value("0.5", float | None, "k") == 0.5
    with pytest.raises(ConfigError):
        parse_value("maybe", bool, "k")


@dataclass(frozen=True)
class _Inner:
    device: str = param("cpu", fingerprint=False)
    layer: int = 11


@dataclass(frozen=True)
class _Outer:
    inner: _Inner = param(_Inner())
    batch: int = param(8, fingerprint=False)
    k: int = 3


def test_fingerprint_excludes_execution_settings():
    assert fingerprint_params(_Outer()) == {"inner": {"layer": 11}, "k": 3}


def test_a_stage_device_of_backbone_follows_the_backbones_device(registry):
    """Tensor stages run where the backbone runs unless set apart."""
    assert build_config("tiny", list(all_stages())).params("refine").device == "auto"
    cfg = build_config("tiny", list(all_stages()), ["backbone.device=cuda:1"])
    assert cfg.params("refine").device == "cuda:1"
    cfg = build_config("tiny", list(all_stages()), ["backbone.device=cuda:1", "refine.device=cpu"])
    assert cfg.params("refine").device == "cpu"


@pytest.mark.parametrize("key", ["workers", "threads_per_worker", "chunk_frames"])
def test_run_counts_below_one_are_refused(registry, key):
    with pytest.raises(ConfigError, match=f"run.{key} must be >= 1"):
        build_config("tiny", list(all_stages()), [f"run.{key}=0"])


def test_paper_preset_sets_the_per_frame_pipeline_and_later_items_win(registry):
    stages = list(all_stages())
    c = build_config("tiny", stages, ["preset=paper", "cluster.k_max=5"])
    assert c.params("background").max_scenes == 1
    assert c.params("cluster").split_gap == 0 and c.params("cluster").k_max == 5
    assert c.params("track").enabled is False
    after = build_config("tiny", stages, ["preset=paper", "cluster.split_gap=3"])
    assert after.params("cluster").split_gap == 3
    assert build_config("tiny", stages, []).params("track").enabled is True
    with pytest.raises(ConfigError, match="unknown preset 'fast'; presets: paper"):
        build_config("tiny", stages, ["preset=fast"])


# ---- `--set` values read as TOML reads them (issue 25)


def test_parse_value_reads_toml_lists_and_strings():
    assert parse_value("[1, 2]", tuple[int, ...], "k") == (1, 2)
    assert parse_value("3", tuple[int, ...], "k") == (3,)
    assert parse_value("", tuple[int, ...], "k") == ()
    assert parse_value('"a b"', str, "k") == "a b"
    assert parse_value("1_000", int, "k") == 1000
    assert parse_value("2", float, "k") == 2.0 and isinstance(parse_value("2", float, "k"), float)
    assert parse_value("1.5", str, "k") == "1.5"  # any text is a string


@pytest.mark.parametrize(
    ("text", "hint", "says"),
    [
        ("1.5", int, "'1.5' is not an integer"),
        ("true", float, "'true' is not a number"),
        ("[1, 2]", str, "is a list; it takes text"),
        ("a,b", tuple[int, ...], "'a,b' is not a list of an integer"),
        ("[1, 2", tuple[int, ...], "does not close it"),
        ("1,2,3", tuple[int, int], "has 3 items; it takes 2"),
        ("x", int | None, "'x' is not an integer (int) or none"),
    ],
)
def test_parse_value_wrong_type_says_what_it_takes(text, hint, says):
    with pytest.raises(ConfigError, match=re.escape(f"k: {text!r}"[:6])) as e:
        parse_value(text, hint, "k")
    assert says in str(e.value) and "\n" not in str(e.value)


def test_a_device_torch_cannot_read_is_a_config_error(registry):
    with pytest.raises(ConfigError, match="refine.device: 'gpu0' is not a device"):
        build_config("tiny", list(all_stages()), ["refine.device=gpu0"])
    assert (
        build_config("tiny", list(all_stages()), ["refine.device=cuda:1"]).params("refine").device == "cuda:1"
    )


@pytest.mark.parametrize(
    ("item", "key", "parsed"),
    [
        ("episodes=2", "episodes", 2),
        ("episodes=4,5", "episodes", [4, 5]),
        ("episodes=[4,5]", "episodes", [4, 5]),
        ("dataset.episodes=[4, 5,]", "episodes", [4, 5]),
        ("dataset.root=/data/x", "root", "/data/x"),
        ("dataset.camera_key=observation.images.front", "camera_key", "observation.images.front"),
    ],
)
def test_dataset_options_read_numbers_and_lists_as_toml(registry, item, key, parsed):
    assert build_config("tiny", list(all_stages()), [item]).dataset.settings[key] == parsed


def test_generator_options_are_checked_and_comma_separated_names_stay_text(registry):
    registry("scenes", 'kind = "builtin"\ngenerator = "mw_scenes"\nroot = "data/x"\n')
    cfg = build_config(
        "scenes", list(all_stages()), ["task=drawer-open-v3,hammer-v3", "distance=2", "azimuth=-50"]
    )
    assert cfg.dataset.options == {"task": "drawer-open-v3,hammer-v3", "distance": 2.0, "azimuth": -50}
    with pytest.raises(ConfigError, match=r"episodes takes an integer \(int\), got \[4, 5\]"):
        build_config("scenes", list(all_stages()), ["episodes=[4,5]"])
    with pytest.raises(ConfigError, match="takes no option 'frames'; options: azimuth, distance"):
        build_config("scenes", list(all_stages()), ["frames=3"])


def test_select_episodes_first_n_or_ids():
    assert select_episodes(None, [3, 1, 2], "w") == [3, 1, 2]
    assert select_episodes(2, [3, 1, 2], "w") == [3, 1]  # the first N in the source's order
    assert select_episodes([2, 3], [3, 1, 2], "w") == [2, 3]  # the ids, in the order given
    assert select_episodes((1,), [3, 1, 2], "w") == [1]


@pytest.mark.parametrize(
    ("spec", "says"),
    [
        (4, "w: episodes=4 asks for the first 4 episodes; it has 3"),
        ([5, 1], "w: episodes [5] do not exist; the dataset has episodes 1..3 (3 in all)"),
        ([1, 1], "names episodes [1] more than once"),
        (0, "N must be >= 1"),
        (True, "episodes takes a number N (the first N episodes) or a list of episode ids"),
        ("4,5", "got '4,5'"),
        ([1.5], "got [1.5]"),
        ([], "got []"),
    ],
)
def test_select_episodes_errors_are_one_line(spec, says):
    with pytest.raises(SourceError) as e:
        select_episodes(spec, [1, 2, 3], "w")
    assert says in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("item", "ids"), [("episodes=1", [0]), ("episodes=1,0", [1, 0]), ("episodes=[1]", [1])]
)
def test_set_episodes_selects_lerobot_episodes(registry, item, ids):
    """The README's `--set episodes=N` (the first N) and `episodes=4,5` / `[4,5]` (those ids)."""
    cfg = build_config("tiny", list(all_stages()), [item])
    assert [e.index for e in open_source(cfg.dataset, progress=False).scan().episodes] == ids


def test_set_episodes_past_the_end_is_one_line_from_the_cli(registry, tmp_path, capsys):
    argv = [
        "features",
        "--dataset",
        "tiny",
        "--store",
        str(tmp_path / "s.zarr"),
        "--dry-run",
        "--no-progress",
    ]
    assert main([*argv, "--set", "episodes=3"]) == 2
    err = capsys.readouterr().err
    assert "episodes=3 asks for the first 3 episodes; it has 2" in err and len(err.splitlines()) == 1
    assert main([*argv, "--set", "episodes=2"]) == 0


def test_moving_a_builtin_root_moves_the_path_read_inside_it():
    """mw_hammer_mcap reads `path` = its root; mw_hammer_hdf5 a file inside its root."""
    stages = list(all_stages())
    mcap = build_config("mw_hammer_mcap", stages, ["dataset.root=/data/elsewhere"]).dataset.settings
    assert mcap["root"] == "/data/elsewhere" and mcap["path"] == "/data/elsewhere"
    hdf5 = build_config("mw_hammer_hdf5", stages, ["dataset.root=/data/h"]).dataset.settings
    assert hdf5["path"] == "/data/h/mw_hammer.hdf5"


def test_a_relative_dataset_root_is_read_from_another_working_directory(
    registry, tmp_path, monkeypatch, tiny_lerobot
):
    """A registry's relative root is the client's; a `dask worker` started in another folder gets the
    pickled source and must read the same files (it once failed: 'data file of episode 0 not found')."""
    import os
    import pickle

    import numpy as np

    monkeypatch.chdir(tmp_path)
    registry(
        "rel", f'kind = "lerobot"\nroot = "{os.path.relpath(tiny_lerobot, tmp_path)}"\nrepo_id = "test/r"\n'
    )
    source = open_source(build_config("rel", list(all_stages()), []).dataset, progress=False)
    want = source.read(0, 2)["image"]
    elsewhere = tmp_path / "worker"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(source)).read(0, 2)["image"], want)
