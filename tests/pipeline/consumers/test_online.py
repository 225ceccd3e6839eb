"""Online (one frame at a time) features equal the store's, from raw source frames, fit state reused."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from fixtures_data import build_tiny_once, moto_s3, register_builtin

from pipeline.cli import main
from pipeline.consumers.online import (
    OnlineFeatures,
    OnlineFeatureSets,
    apply_overrides,
    config_from_store,
    feature_array,
)
from pipeline.engine.config import ConfigError, build_config
from pipeline.engine.dataset_source import open_source
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import run
from pipeline.store import open_store

pytestmark = pytest.mark.integration

# The store's backbone runs its 6 frames as one batch (attend.batch_size 16, chunks of 6); online
# runs them one at a time or in other batches, and the values must still be bit-identical. At the
# default 224 px the CPU kernels give every frame the same result in any batch; at 112 px some
# float16 roundings differ between batch sizes (docs/eval.md).
SETS = ["run.chunk_frames=6"]


@pytest.fixture(scope="module")
def shapes_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("online")
    register_builtin(tmp / "reg", "tiny_shapes", "shapestacks_sim", tmp / "ds", images=6, seed=3)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
        config = build_config("tiny_shapes", list(all_stages()), SETS)
        source = open_source(config.dataset, progress=False)
        store = tmp / "s.zarr"
        run(config, store, source, progress=False, echo=lambda s: None)
        yield store, source


@pytest.mark.parametrize(
    ("feature_set", "skip"),
    [
        ("soft", ()),
        ("soft", ("refine",)),
        ("soft_geom", ("refine",)),
        ("soft_where", ()),
        ("flat_cls", ()),
        ("flat_pool", ()),
    ],
)
def test_online_equals_store(shapes_store, feature_set, skip):
    store, source = shapes_store
    raw = source.read(0, 6)
    online = OnlineFeatures(store, feature_set, skip=skip)
    got = np.stack(
        [
            online.vector(
                raw["image"][i],
                raw["state"][i],
                episode_index=int(raw["episode_index"][i]),
                frame_index=int(raw["frame_index"][i]),
            )
            for i in range(6)
        ]
    )
    stored = zarr.open_group(str(store), mode="r")[feature_array(feature_set)][...]
    assert got.shape == stored.shape and got.dtype == stored.dtype
    np.testing.assert_array_equal(got, stored)
    if feature_set == "soft":
        assert np.abs(got).sum() > 0  # slots were found, not all zero-filled


@pytest.mark.parametrize("batch", [2, 4, 6])
@pytest.mark.parametrize("feature_set", ["soft_geom", "soft_where", "flat_pool"])
def test_online_equals_store_whatever_the_batch_size(shapes_store, feature_set, batch):
    """eval-bc batches frames of several environments; the vectors must not depend on the batch."""
    store, source = shapes_store
    raw = source.read(0, 6)
    online = OnlineFeatures(store, feature_set)
    got = np.concatenate(
        [
            online.vectors(raw["image"][i : i + batch], state=raw["state"][i : i + batch])
            for i in range(0, 6, batch)
        ]
    )
    stored = zarr.open_group(str(store), mode="r")[feature_array(feature_set)][...]
    np.testing.assert_array_equal(got, stored)


def test_soft_compact_sees_the_same_input_online_and_stored(shapes_store):
    """soft_compact is soft_geom through a projection fitted on the stored rows; at rollout the same
    projection runs on the online soft_geom, so the policy's input must be the stored one."""
    from pipeline.eval.bc_inputs import SlotProjection

    store, source = shapes_store
    raw = source.read(0, 6)
    stored = zarr.open_group(str(store), mode="r")[feature_array("soft_geom")][...]
    slots = int(zarr.open_group(str(store), mode="r")["bind/fit/reference"].shape[0])
    projection = SlotProjection.fit(stored, slots)
    online = OnlineFeatures(store, "soft_geom").vectors(raw["image"], state=raw["state"])
    np.testing.assert_array_equal(projection.transform(online), projection.transform(stored))
    assert projection.transform(stored).shape == (6, projection.out_dim)


def test_one_batch_mixing_feature_sets_gives_each_frame_its_sets_stored_vector(shapes_store):
    """eval-bc's batch mixes the environments of every feature set: each frame gets its own set's
    stored vector, two labels may read one set, and a set with no frames in the batch is left out.
    The shared stages run once: the backbone twice (with and without the rollout), not per set."""
    import pipeline.consumers.online as online_module

    store, source = shapes_store
    raw = source.read(0, 6)
    labels = {
        "soft": "soft",
        "geom": "soft_geom",
        "compact": "soft_geom",
        "cls": "flat_cls",
        "pool": "flat_pool",
    }
    sets = OnlineFeatureSets(store, {**labels, "where": "soft_where"})
    rows = {"soft": [4, 0], "geom": [1], "compact": [1, 5], "cls": [2, 3], "pool": [5], "where": []}
    calls = []
    real = online_module.call_stage

    def counted(stage, *a, **kw):
        calls.append(stage.name)
        return real(stage, *a, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(online_module, "call_stage", counted)
        got = sets.vectors(rows, raw["image"], state=raw["state"])
    assert set(got) == set(labels)  # "where" had no frames
    root = zarr.open_group(str(store), mode="r")
    for label, (vectors, seconds) in got.items():
        stored = root[feature_array(labels[label])][...]
        np.testing.assert_array_equal(vectors, stored[rows[label]], err_msg=label)
        assert seconds > 0
    assert calls.count("attend") == 2 and calls.count("ingest") == 1 and calls.count("bind") == 1


def test_flat_sets_skip_the_rollout(shapes_store):
    store, _ = shapes_store
    assert OnlineFeatures(store, "flat_cls").config.params("attend").rollout_dtype == "none"
    assert OnlineFeatures(store, "soft").config.params("attend").rollout_dtype != "none"


def test_only_needed_stages_run_and_fit_state_is_the_stores(shapes_store):
    store, _ = shapes_store
    online = OnlineFeatures(store, "soft")  # refine changes no array bind/vector is made from
    assert online.stage_names == ("ingest", "attend", "background", "cluster", "describe", "bind")
    assert "describe/slots" in online.arrays and "describe/centroid" not in online.arrays
    g = zarr.open_group(str(store), mode="r")
    np.testing.assert_array_equal(online.state["bind"]["reference"], g["bind/fit/reference"][...])
    np.testing.assert_array_equal(online.state["background"]["bg_keys"], g["background/fit/bg_keys"][...])
    assert OnlineFeatures(store, "flat_cls").stage_names == ("ingest", "attend", "flat_cls")


def test_config_rebuilt_from_store(shapes_store):
    store, _ = shapes_store
    config = config_from_store(store)
    assert config.params("ingest").size == 224
    assert config.run.chunk_frames == 6
    assert isinstance(config.params("background").heads, tuple)
    assert config.dataset.name == "tiny_shapes"


def test_bad_requests(shapes_store, tmp_path):
    store, _ = shapes_store
    with pytest.raises(ConfigError, match="unknown feature set"):
        OnlineFeatures(store, "nope")
    with pytest.raises(ConfigError, match="result-defining"):
        OnlineFeatures(store, "soft", overrides=["cluster.k_max=3"])
    OnlineFeatures(store, "flat_cls", overrides=["attend.threads=1"])  # execution setting: fine
    with pytest.raises(ConfigError, match="disabled or skipped"):
        OnlineFeatures(store, "soft", skip=("cluster",))
    with pytest.raises(ConfigError, match="no feature store"):
        OnlineFeatures(tmp_path / "missing.zarr")


def test_a_stage_whose_upstream_was_rebuilt_is_refused(shapes_store, tmp_path, monkeypatch):
    """The runner's planner decides freshness online too: attend rebuilt alone (`--only attend`
    with another top_fraction) leaves background, cluster, describe, bind and flat_cls built on the old
    attend, so their store values no longer match what online would compute."""
    import shutil

    store, source = shapes_store
    copy = tmp_path / "s.zarr"
    shutil.copytree(store, copy)
    shutil.copytree(store.with_name(store.name + ".soft"), copy.with_name(copy.name + ".soft"))
    monkeypatch.setenv("SOFT_DATASETS", str(store.parent / "reg"))
    config = build_config("tiny_shapes", list(all_stages()), [*SETS, "attend.top_fraction=0.2"])
    run(config, copy, source, only="attend", progress=False, echo=lambda s: None)
    for feature_set, stale in (("soft", "background"), ("flat_cls", "flat_cls")):
        with pytest.raises(
            ConfigError, match=rf"stage {stale} is not current \(stale: upstream changed: attend\)"
        ):
            OnlineFeatures(copy, feature_set)
    OnlineFeatures(store, "soft")  # the original store is untouched and current


def test_motion_is_left_out_online_unless_cluster_uses_it(shapes_store, tmp_path, monkeypatch):
    """motion needs each episode's still picture (`fit_per_episode`), which a rollout's new episode
    lacks: online leaves it out while cluster ignores it (motion_cut 1, the default: `uses_optional`),
    and refuses a store whose cluster was built reading it, naming the parameter to change."""
    import shutil

    store, source = shapes_store
    monkeypatch.setenv("SOFT_DATASETS", str(store.parent / "reg"))
    for name, sets, refused in (("on", [], False), ("cut", ["cluster.motion_cut=0.5"], True)):
        copy = tmp_path / f"{name}.zarr"
        shutil.copytree(store, copy)
        shutil.copytree(store.with_name(store.name + ".soft"), copy.with_name(copy.name + ".soft"))
        config = build_config("tiny_shapes", list(all_stages()), [*SETS, "motion.enabled=true", *sets])
        run(config, copy, source, progress=False, echo=lambda s: None)
        assert "motion" in set(zarr.open_group(str(copy), mode="r").group_keys())
        if refused:
            with pytest.raises(
                ConfigError,
                match=r"stage cluster reading motion/moving \(cluster.motion_cut=0.5\).*stage motion fits "
                r"per episode.*with the default cluster.motion_cut=1.0 for rollouts",
            ):
                OnlineFeatures(copy, "soft")
        else:
            assert "motion" not in OnlineFeatures(copy, "soft").stage_names
        assert OnlineFeatures(copy, "flat_cls").stage_names == ("ingest", "attend", "flat_cls")


def test_any_per_episode_stage_is_left_out_and_a_store_needing_it_refused(shapes_store, monkeypatch):
    """The declaration decides, not a stage's name: with background declared `fit_per_episode`,
    online leaves it out, flat_cls (which does not need it) still runs, and soft, whose cluster reads
    background/keep whatever its parameters, is refused."""
    import dataclasses

    from pipeline.consumers import online as online_module

    store, _ = shapes_store
    stages = tuple(dataclasses.replace(s, fit_per_episode=s.name == "background") for s in all_stages())
    monkeypatch.setattr(online_module, "all_stages", lambda: stages)
    assert OnlineFeatures(store, "flat_cls").stage_names == ("ingest", "attend", "flat_cls")
    with pytest.raises(
        ConfigError,
        match=r"stage cluster reading background/keep, which bind/vector is computed from; stage "
        r"background fits per episode.*No rollout can get this store's bind/vector",
    ):
        OnlineFeatures(store, "soft")
    with pytest.raises(ConfigError, match="comes from stage background, which fits per episode"):
        OnlineFeatures(store, "background/keep")


def test_optional_reads_change_only_the_writes_declared(shapes_store):
    """`Stage.optional_changes` is what lets online features leave a stage out: with and without
    its optional reads, every other write of the stage is identical."""
    store, source = shapes_store
    g = zarr.open_group(str(store), mode="r")
    online = OnlineFeatures(store, "soft")
    arrays = {**online.compute(source.read(0, 6)), "refine/masks": g["refine/masks"][:6]}
    declared = [s for s in all_stages() if s.optional_changes is not None]
    assert declared
    for s in declared:
        params, state = online.config.params(s.name), online.state.get(s.name, {})
        inputs = {r: arrays[r] for r in s.reads}
        full = s.compute(params, {**inputs, **{r: arrays[r] for r in s.optional_reads}}, state)
        bare = s.compute(params, inputs, state)
        for name in set(s.writes) - set(s.optional_changes):
            np.testing.assert_array_equal(full[name], bare[name], err_msg=f"{s.name}: {name}")
        assert any(not np.array_equal(full[n], bare[n]) for n in s.optional_changes), s.name


def test_tensor_stages_follow_a_backbone_device_given_online(registry):
    """A store's stages that ran where the backbone ran follow `attend.backbone.device` given online."""
    built = build_config("tiny", list(all_stages()), ["backbone.device=cpu"])
    moved = apply_overrides(built, ["attend.backbone.device=cuda"])
    assert moved.params("attend").backbone.device == "cuda"
    assert {moved.params(s).device for s in ("background", "cluster", "odin", "maskcut", "refine")} == {
        "cuda"
    }
    kept = apply_overrides(built, ["attend.backbone.device=cuda", "refine.device=cpu"])
    assert kept.params("refine").device == "cpu" and kept.params("cluster").device == "cuda"


# ---- an Icechunk store ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_icechunk(tmp_path_factory, tiny_lerobot):
    """The tiny store built into a local Icechunk repository, once per session. Read it only."""
    return build_tiny_once(tmp_path_factory, tiny_lerobot, "tiny.icechunk")


def _online_vectors(store, feature_set: str, raw) -> np.ndarray:
    """The feature set of every frame, 4 frames a batch (the store's chunks: FAST_STORE)."""
    online = OnlineFeatures(store, feature_set)
    n = len(raw["image"])
    return np.concatenate(
        [online.vectors(raw["image"][i : i + 4], state=raw["state"][i : i + 4]) for i in range(0, n, 4)]
    )


def test_online_on_an_icechunk_store_equals_the_directory_store(tiny_store, tiny_icechunk):
    """Configuration, freshness and fit state come through the snapshot: the same vectors as the
    directory store's online features, and as the stored ones."""
    config = config_from_store(tiny_icechunk)
    assert config == config_from_store(tiny_store)
    raw = open_source(config.dataset, progress=False).read(0, 20)
    for feature_set in ("soft", "flat_cls"):
        got = _online_vectors(tiny_icechunk, feature_set, raw)
        np.testing.assert_array_equal(got, _online_vectors(tiny_store, feature_set, raw))
        stored = open_store(tiny_icechunk).read_arrays([feature_array(feature_set)])
        np.testing.assert_array_equal(got, stored[feature_array(feature_set)])
    online = OnlineFeatures(tiny_icechunk, "soft")
    assert online.state["bind"].keys() == OnlineFeatures(tiny_store, "soft").state["bind"].keys()
    with pytest.raises(ConfigError, match=f"no feature store at {tiny_icechunk.with_name('none.icechunk')}"):
        config_from_store(tiny_icechunk.with_name("none.icechunk"))


def test_online_on_an_s3_store(tiny_store, monkeypatch, tmp_path):
    config = config_from_store(tiny_store)
    raw = open_source(config.dataset, progress=False).read(0, 8)
    with moto_s3(monkeypatch, tmp_path) as bucket:
        url = f"s3://{bucket}/stores/tiny"
        assert main(["import-zarr", str(tiny_store), url]) == 0
        assert config_from_store(url) == config
        np.testing.assert_array_equal(
            _online_vectors(url, "flat_cls", raw), _online_vectors(tiny_store, "flat_cls", raw)
        )


def test_a_bfloat16_store_gives_the_same_vectors_online(shapes_store, tmp_path):
    """`attend.backbone.precision` is read back from the store: a bfloat16 store's vectors come out
    of the online path bit for bit, one frame at a time, and differ from the float32 store's."""
    fp32_store, source = shapes_store
    config = build_config("tiny_shapes", list(all_stages()), [*SETS, "attend.backbone.precision=bfloat16"])
    store = tmp_path / "bf16.zarr"
    run(config, store, source, progress=False, echo=lambda s: None)
    raw = source.read(0, 6)
    online = OnlineFeatures(store, "soft_geom")
    assert online.config.params("attend").backbone.precision == "bfloat16"
    got = np.stack([online.vector(raw["image"][i], raw["state"][i]) for i in range(6)])
    stored = zarr.open_group(str(store), mode="r")[feature_array("soft_geom")][...]
    np.testing.assert_array_equal(got, stored)
    cls = zarr.open_group(str(store), mode="r")["attend/cls_token"][...]
    assert not np.array_equal(cls, zarr.open_group(str(fp32_store), mode="r")["attend/cls_token"][...])
