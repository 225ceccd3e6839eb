from __future__ import annotations

from dataclasses import dataclass

import pytest

from pipeline.engine.config import ConfigError, build_config, fingerprint_params, known_datasets, parse_value
from pipeline.engine.registry import all_stages
from pipeline.engine.stage import param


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
