"""Features for one frame at a time, through the same stage code the runner uses.

A policy rolled out in a simulator sees one new image per step and must get the
feature vector it was trained on. `OnlineFeatures` opens a finished store,
rebuilds the effective configuration the store was made with (root attribute
``config``), loads every fitted stage's state (``<stage>/fit/`` arrays: the
background reference keys, the bind reference slots) and then, for each new
frame, calls every stage the requested feature set depends on (the planner's
walk; freshness checked by the planner too) through the runner's own
``call_stage``, in registry order, starting from ``ingest`` on the raw
``source/*`` arrays. Nothing is refitted, so a frame of the store gives the
store's own values (up to the float rounding of a different batch size in
``attend``; see docs/eval.md).

Stages the feature set does not depend on are not run (odin, maskcut for
``soft``), and neither is the attention rollout when nothing needed reads it
(``flat_cls``, ``flat_pool``). The walk is over arrays
(`pipeline.engine.planner.arrays_needed`): an optional read counts only for the
writes it changes (`Stage.optional_changes`). describe uses the CRF masks only
for its pixel geometry, which no BC vector reads, so ``soft``, ``soft_geom`` and
``soft_where`` run without ``refine``, the costliest per-frame step after the
backbone. The tests check the vectors are the store's. ``skip`` leaves further
stages out as if disabled: their arrays are absent and downstream
``optional_reads`` are missing, exactly as the runner does.

A stage whose fit state is keyed by the dataset's episodes (`Stage.fit_per_episode`: motion's
still picture per episode) has nothing for a rollout's new episode, so it is left out too. A
store whose feature set is computed from such a stage's arrays, through a read its reader's
parameters use (`Stage.uses_optional`: cluster reads motion only with ``motion_cut`` < 1), is
refused, naming the reader, the array and the parameters to build with instead.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import typing
from collections.abc import Callable, Container, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.consumers.loader import FEATURE_SETS
from pipeline.core.stage import Stage
from pipeline.engine.config import (
    Config,
    ConfigError,
    DatasetEntry,
    RunParams,
    fingerprint_params,
    override,
    split_override,
)
from pipeline.engine.planner import (
    INGEST,
    Status,
    arrays_needed,
    group_of,
    is_enabled,
    needed_by,
    plan,
    writers,
)
from pipeline.engine.registry import all_stages
from pipeline.engine.runner import published_state
from pipeline.engine.tasks import SOURCE_PREFIX, call_stage, read_fit_state
from pipeline.store import Store, open_store, store_location
from schemas import SPECS


def feature_array(feature_set: str) -> str:
    """Store array of a feature set name (or an explicit ``group/array`` name)."""
    if feature_set in FEATURE_SETS:
        return FEATURE_SETS[feature_set]
    if feature_set in SPECS:
        return feature_set
    raise ConfigError(
        f"unknown feature set {feature_set!r}; known: {', '.join(FEATURE_SETS)} (or any store array name)"
    )


# --- configuration from a store -----------------------------------------------------------------


def rebuild_params(cls: type, data: Mapping[str, Any]) -> Any:
    """A Params dataclass from its stored ``dataclasses.asdict`` form (JSON: tuples became lists)."""
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue  # a field added after the store was written: its default
        value, hint = data[f.name], hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            value = rebuild_params(hint, value)
        elif typing.get_origin(hint) is tuple or hint is tuple:
            value = tuple(value)
        kw[f.name] = value
    return cls(**kw)


def config_from_store(store_path: Path | str | Store, stages: Iterable[Stage] | None = None) -> Config:
    """The effective configuration a store was built with (its root attribute ``config``): a store
    location (a directory, PATH.icechunk, s3://, gs://) or a store opened already (`open_store`)."""
    store = store_path if isinstance(store_path, Store) else open_store(store_location(store_path))
    if not store.exists():
        raise ConfigError(f"no feature store at {store.path}; run `soft features` first")
    stored = store.attrs().get("config")
    if not stored:
        raise ConfigError(f"store {store.path} has no recorded configuration (root attribute 'config')")
    ds = dict(stored["dataset"])
    entry = DatasetEntry(
        name=ds.pop("name"),
        kind=ds.pop("kind"),
        options=dict(ds.pop("options", {})),
        settings=ds,
        file=Path("<store>"),
    )
    params = {}
    for s in stages if stages is not None else all_stages():
        data = stored.get("stages", {}).get(s.name)
        try:
            params[s.name] = rebuild_params(s.params, data) if data is not None else s.params()
        except (TypeError, ValueError) as e:
            raise ConfigError(
                f"store {store.path}: stored parameters of stage {s.name} invalid: {e}"
            ) from None
    run = rebuild_params(RunParams, stored.get("run", {}))
    return Config(dataset=entry, stage_params=params, run=run)


def apply_overrides(config: Config, overrides: Iterable[str]) -> Config:
    """`stage.key=value` overrides that do not change results (device, threads, batch size).

    A fingerprinted parameter would make the online features differ from the
    store's: refused with the key named.
    """
    params = dict(config.stage_params)
    for item in overrides:
        key, value = split_override(item, "attend.threads=2")
        head, _, rest = key.partition(".")
        if head not in params or not rest:
            raise ConfigError(f"online override {item!r}: expected STAGE.KEY=VALUE, e.g. attend.threads=2")
        new = override(params[head], head, rest, value)
        if fingerprint_params(new) != fingerprint_params(params[head]):
            raise ConfigError(
                f"online override {item!r} changes a result-defining parameter; the online features would "
                "no longer match the store (only device, threads, batch size may change)"
            )
        params[head] = new
    return dataclasses.replace(config, stage_params=params)


# --- the online computation ---------------------------------------------------------------------


def _producer(array_name: str) -> str:
    return SPECS[array_name].stage


class OnlineFeatures:
    """Compute a store's feature set for new frames, one (or a few) at a time.

    ``OnlineFeatures(store, "soft").vector(image, state=state)`` gives the same
    vector the runner stores for a frame with that image. `store`: a directory store or an Icechunk
    one (PATH.icechunk, s3://, gs://), read at one snapshot (main's tip when it opens): the
    configuration, the freshness check and the fit state all come from that snapshot.
    """

    def __init__(
        self,
        store_path: Path | str,
        feature_set: str = "soft",
        *,
        skip: Iterable[str] = (),
        overrides: Iterable[str] = (),
    ) -> None:
        self.store_path = store_location(store_path)
        self.store = open_store(self.store_path)
        self.output = feature_array(feature_set)
        self.config = apply_overrides(config_from_store(self.store), overrides)
        by_name = {s.name: s for s in all_stages()}
        skip = set(skip)
        unknown = skip - set(by_name)
        if unknown:
            raise ConfigError(
                f"online: unknown stage(s) to skip {sorted(unknown)}; stages: {', '.join(by_name)}"
            )
        enabled = {n for n, s in by_name.items() if n not in skip and is_enabled(s, self.config)}
        per_episode = {n for n in enabled if by_name[n].fit_per_episode}
        active = enabled - per_episode
        target = _producer(self.output)
        if target not in active:
            why = "fits per episode: a new episode has no fit state" if target in per_episode else ""
            raise ConfigError(
                f"online: {self.output} comes from stage {target}, which {why or 'is disabled or skipped'}"
            )
        self._check_per_episode(per_episode, active)
        self.stages = self._needed(target, by_name, active)
        self.stage_names = tuple(s.name for s in self.stages)  # registry order
        self._check_published()
        self.config = _without_unread_rollout(self.config, self.stages)
        root = self.store.root_group() if any(s.fit for s in self.stages) else None
        self.state = {s.name: read_fit_state(root, s.name) for s in self.stages if s.fit}

    def _check_per_episode(self, left_out: set[str], active: set[str]) -> None:
        """Refuse a store whose output is computed from an array of a left-out per-episode stage
        (`Stage.fit_per_episode`): a rollout's new episode has no fit state, so online features
        cannot give it the values the store was built with. Only reads the reading stage's
        parameters use count (`Stage.uses_optional`: cluster ignores motion at `motion_cut` 1,
        the default), through the planner's array walk."""
        stages = [s for s in all_stages() if s.name in active | left_out]
        by_array = {w: s for s in stages for w in s.writes + s.optional_writes}
        for array, by in needed_by(self.output, stages, self.config).items():
            producer, reader = by_array[array], by_array[by]
            if producer.name not in left_out or reader.name in left_out:
                continue
            using = _parameters_using(reader, self.config.params(reader.name), array)
            built = ", ".join(f"{reader.name}.{k}={v}" for k, v, _ in using)
            fix = ", ".join(f"{reader.name}.{k}={d}" for k, _, d in using)
            raise ConfigError(
                f"online: store {self.store_path} was built with stage {reader.name} reading {array}"
                f"{f' ({built})' if built else ''}, which {self.output} is computed from; stage "
                f"{producer.name} fits per episode (its fit state is keyed by the dataset's episodes) and "
                "a rollout's new episode has none. "
                + (
                    f"Build the store with the default {fix} for rollouts"
                    if fix
                    else f"No rollout can get this store's {self.output}"
                )
            )

    def _needed(self, target: str, by_name: dict[str, Stage], active: set[str]) -> list[Stage]:
        """The active stages that make an array the output is computed from (the planner's array
        walk), in registry order; a required read of an inactive stage is an error. A stage whose
        optional reads change nothing the output needs is left out (refine, for the BC vectors)."""
        stages = all_stages()
        self.arrays = arrays_needed(self.output, [s for s in stages if s.name in active], self.config)
        need = {s.name for s in stages for w in s.writes + s.optional_writes if w in self.arrays}
        by_group = writers(stages)
        for name in sorted(need):
            for r in by_name[name].reads:
                up = by_group.get(group_of(r))
                if up is not None and up != name and up not in active:
                    raise ConfigError(
                        f"online: stage {name} reads {r}, but stage {up} is disabled or skipped"
                    )
        return [s for s in stages if s.name in need]

    def _check_published(self) -> None:
        """Every needed stage is current: the planner, on the store's published state, finds it fresh.

        The planner is the runner's, so code, parameters and upstream fingerprints all count. Rollout
        frames do not come from the dataset, so ingest's source part is the one the store recorded.
        """
        store, stages = self.store, all_stages()
        published = published_state(store, stages)
        ingest = next(s for s in stages if s.name == INGEST)
        built = published.manifests.get(group_of(ingest.writes[0]))
        if not built:
            raise ConfigError(f"store {self.store_path}: stage ingest is not published; run `soft features`")
        own = set(ingest.code_modules)
        source = {
            "source": built.get("source"),
            "code": {m: d for m, d in (built.get("code") or {}).items() if m not in own},
        }
        n_frames = int(built.get("n_frames") or store.attrs().get("n_frames") or 0)
        plans = {p.stage.name: p for p in plan(stages, self.config, published, source, n_frames)}
        for s in self.stages:
            p = plans[s.name]
            if p.status not in (Status.FRESH, Status.RESTORE):  # restore: same fingerprint, arrays dropped
                raise ConfigError(
                    f"store {self.store_path}: stage {s.name} is not current ({p.status}: {p.reason}); "
                    "run `soft features` on it first"
                )

    def call(
        self, stage: Stage, read: Callable[[str], np.ndarray], present: Container[str], frames: int
    ) -> dict[str, np.ndarray]:
        """`stage` on `frames` frames with this store's parameters and fit state: its reads, and the
        optional reads its parameters use that are `present`, each got by `read`."""
        params, state = self.config.params(stage.name), self.state.get(stage.name, {})
        wanted = [*stage.reads, *(r for r in stage.optional_used(params) if r in present)]
        inputs = {r: read(r) for r in wanted}
        return call_stage(stage, params, inputs, state, frames, f"an online batch of {frames} frames")

    def compute(self, source: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The output and every array it is computed from, for a batch of raw frames.

        `source` holds ``image`` (B,H,W,3) u8 and optionally ``state`` (B,S), ``action`` (B,A),
        ``episode_index``, ``frame_index`` (B,) and ``timestamp`` (B,): what a Source's
        ``read`` returns.
        """
        arrays = source_arrays(source)
        b = len(arrays[SOURCE_PREFIX + "image"])
        for s in self.stages:
            arrays.update(self.call(s, arrays.__getitem__, arrays, b))
        # a needed stage's other writes may lack a skipped optional read (describe's pixel geometry
        # without the CRF): only the arrays the output is computed from are returned
        return {k: v for k, v in arrays.items() if k in self.arrays}

    def vectors(self, images: np.ndarray, **source: np.ndarray) -> np.ndarray:
        """(B, D) feature vectors of a batch of frames."""
        return self.compute({"image": images, **source})[self.output]

    def vector(
        self,
        image: np.ndarray,
        state: np.ndarray | None = None,
        *,
        episode_index: int = 0,
        frame_index: int = 0,
        timestamp: float = 0.0,
    ) -> np.ndarray:
        """(D,) feature vector of one frame (H,W,3) u8."""
        src: dict[str, np.ndarray] = {
            "episode_index": np.array([episode_index], np.int64),
            "frame_index": np.array([frame_index], np.int64),
            "timestamp": np.array([timestamp], np.float64),
        }
        if state is not None:
            src["state"] = np.asarray(state, np.float32).reshape(1, -1)
        return self.vectors(np.asarray(image)[None], **src)[0]


def source_arrays(source: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``source/*`` arrays of a batch of raw frames (`OnlineFeatures.compute`'s `source`), with what a
    rollout does not have (episode, frame, action) filled in."""
    image = np.asarray(source["image"])
    if image.ndim != 4:
        raise ValueError(f"online: image must be a batch (B,H,W,3), got {image.shape}; use vector()")
    b = image.shape[0]
    raw = {
        "image": image.astype(np.uint8, copy=False),
        "episode_index": np.zeros(b, np.int64),
        "frame_index": np.arange(b, dtype=np.int64),
        "timestamp": np.zeros(b, np.float64),
        "action": np.zeros((b, 1), np.float32),
        "state": np.zeros((b, 1), np.float32),
    }
    raw.update({k: np.asarray(v) for k, v in source.items() if k != "image"})
    return {SOURCE_PREFIX + k: v for k, v in raw.items()}


class OnlineFeatureSets:
    """Several feature sets of one store over one batch of frames, each frame read by one of them.

    eval-bc steps the environments of every feature set together, so one batch mixes them, and their
    walks overlap: the backbone forward for all, background to bind for the soft sets. A stage runs
    once over every frame whose set reaches it with the same parameters after the same stages, so a
    frame gets what its set's own `OnlineFeatures` gives it (up to the float rounding of another batch
    size in ``attend``), and the backbone sees one batch, 1.3-2x cheaper a frame than a few small ones
    on CPU (docs/eval.md). Keyed by label, so two labels may read one feature set (``soft_compact``
    reads ``soft_geom``) and share all of it.
    """

    def __init__(
        self, store_path: Path | str, feature_sets: Mapping[str, str], *, overrides: Iterable[str] = ()
    ) -> None:
        """`feature_sets`: label -> feature set (or store array) name."""
        by_name = {n: OnlineFeatures(store_path, n, overrides=overrides) for n in set(feature_sets.values())}
        self.online = {label: by_name[name] for label, name in feature_sets.items()}
        self.stages = [s for s in all_stages() if any(s.name in o.stage_names for o in by_name.values())]

    def vectors(
        self, rows: Mapping[str, np.ndarray], images: np.ndarray, **source: np.ndarray
    ) -> dict[str, tuple[np.ndarray, float]]:
        """Per label in `rows`, the (len(rows[label]), D) vectors of frames ``images[rows[label]]`` and
        the seconds of its share of the work (a shared stage's time split by frames)."""
        arrays = source_arrays({"image": images, **source})
        b = len(images)
        rows = {k: np.asarray(v, np.int64) for k, v in rows.items() if len(v)}
        # a computation: (the frames it ran on, sorted; its arrays), keyed by the stages and parameters
        # that led to it; per label, the computation holding each array it has so far
        done: dict[tuple, tuple[np.ndarray, dict[str, np.ndarray]]] = {(): (np.arange(b), arrays)}
        lineage: dict[str, tuple] = dict.fromkeys(rows, ())
        where = {label: dict.fromkeys(arrays, ()) for label in rows}
        seconds = dict.fromkeys(rows, 0.0)

        def take(label: str, name: str, *, at: np.ndarray) -> np.ndarray:
            held, values = done[where[label][name]]
            return values[name][np.searchsorted(held, at)]

        for s in self.stages:
            groups: dict[tuple, list[str]] = {}
            for label in rows:
                online = self.online[label]
                if s.name in online.stage_names:
                    key = (*lineage[label], (s.name, online.config.params(s.name)))
                    groups.setdefault(key, []).append(label)
            for key, members in groups.items():
                at = np.unique(np.concatenate([rows[m] for m in members]))
                first = members[0]
                t0 = time.perf_counter()
                out = self.online[first].call(s, functools.partial(take, first, at=at), where[first], len(at))
                dt = time.perf_counter() - t0
                done[key] = (at, out)
                for m in members:
                    lineage[m] = key
                    where[m].update(dict.fromkeys(out, key))
                    seconds[m] += dt * len(rows[m]) / len(at)
        return {
            label: (take(label, self.online[label].output, at=r), seconds[label]) for label, r in rows.items()
        }


def _without_unread_rollout(config: Config, stages: list[Stage]) -> Config:
    """Skip the attention rollout when no needed stage reads it (flat feature sets): it changes no
    other attend array and costs about a quarter of attend's time per frame."""
    reads = {r for s in stages for r in s.chunk_inputs(config.params(s.name))}
    if "attend/rollout" in reads or "attend" not in config.stage_params:
        return config
    params = dict(config.stage_params)
    params["attend"] = dataclasses.replace(params["attend"], rollout_dtype="none")
    return dataclasses.replace(config, stage_params=params)


def _parameters_using(stage: Stage, params: Any, array: str) -> list[tuple[str, Any, Any]]:
    """(name, value, default) of each of `params` whose default alone would have `stage` ignore the
    optional read `array` (`Stage.uses_optional`): cluster's motion_cut for motion/moving."""
    if stage.uses_optional is None or array not in stage.optional_used(params):
        return []
    defaults = stage.params()
    out = []
    for f in dataclasses.fields(params):
        value, default = getattr(params, f.name), getattr(defaults, f.name)
        if value == default:
            continue
        try:
            ignored = array not in stage.optional_used(dataclasses.replace(params, **{f.name: default}))
        except ValueError:  # the default clashes with another setting (k_min > k_max): not alone
            ignored = False
        if ignored:
            out.append((f.name, value, default))
    return out
