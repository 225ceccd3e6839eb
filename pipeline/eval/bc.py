"""`soft eval-bc`: behaviour cloning per feature set, rolled out in the simulator (paper Table II).

The protocol follows R3M's evaluation, which the paper follows, where it matters
(docs/eval.md says what differs and why):

- input: the feature vector plus the proprioceptive state (``--no-state``: the
  feature alone, the paper's eq. 2);
- policy: BatchNorm on the input, MLP 256-256, Adam lr 1e-3, batch 32, 20k
  steps, checkpoints at evenly spaced steps (`pipeline.eval.bc_policy`);
- per seed (demo draw, policy init, scenes): every checkpoint runs on the same
  `screen` scenes; the best one (ties: the later) then runs on `fresh` scenes it
  has never seen. The table reports both: best-of-checkpoints, comparable with
  R3M and the paper, which report the best of their evaluations, and biased
  upwards by the choice; and the fresh-scene rate, which is not;
- 95% intervals: Wilson on the successes pooled over seeds; the per-seed rates
  are listed beside them;
- ``flat_attn``: the frozen patch tokens, pooled by a learned attention query trained with the
  policy (`bc_policy.AttentionPoolPolicy`; the store keeps attend/feats for it: retention all);
- calibration rows: ``blind`` (state only) and ``oracle`` (state + the
  simulator's object state). An oracle that fails means a broken harness, not
  a weak representation; the table says so.

Rollouts step `envs` environments in lockstep and batch the backbone across them
(`pipeline.eval.bc_rollout`); every feature set of a seed rolls out together (`SeedRun`), so a
batch mixes them and they share its backbone forward. Image feature sets go through
`pipeline.consumers.online`, the runner's stage code with the store's fit state; soft sets skip
the CRF, flat sets skip the rollout too. Outputs under data/eval/<dataset>/: bc.csv (one row
per feature set and seed), bc_episodes.csv (every episode, with its steps),
bc.png.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import ConfigError
from pipeline.engine.planner import INGEST
from pipeline.engine.tables import aligned
from pipeline.eval.bc_inputs import (
    COMPONENTS,
    FITTED_SETS,
    SOURCES,
    TOKEN_SETS,
    ProjectedPolicy,
    SlotProjection,
)
from pipeline.eval.bc_policy import (
    POOL_HEAD_WIDTH,
    POOL_QUERIES,
    AttentionPoolPolicy,
    Checkpoint,
    TrainSettings,
    train_policy,
)
from pipeline.eval.bc_rollout import (
    FRESH_BASE,
    SCREEN_BASE,
    BatchInputs,
    Job,
    Outcome,
    RolloutEnv,
    Scene,
    run_lockstep,
    simulator_for,
    supported_datasets,
)
from pipeline.eval.bc_tokens import TokenInputs, TokenTable, token_dir
from pipeline.eval.common import up_to_date_store
from pipeline.eval.intervals import mcnemar_exact, wilson

__all__ = ["Protocol", "TrainSettings", "eval_bc", "simulator_for", "supported_datasets", "train_policy"]

DEFAULT_SETS = ("soft", "soft_geom", "flat_cls", "flat_pool")
CALIBRATION_SETS = ("blind", "oracle")
EVAL_DIR = Path("data/eval")
DEFAULT_DEMOS = {"mw_hammer": 10, "sim_pickupcup": 100}  # the paper's Table II settings
HORIZON_CAP = 500  # R3M's horizon
HORIZON_FACTOR = 3  # default horizon: 3x the longest demonstration, capped


@dataclass(frozen=True)
class Protocol:
    demos: int | None = None  # None: DEFAULT_DEMOS of the simulator
    seeds: int = 3
    # The first seed: seeds first_seed..first_seed + seeds - 1, so one suite's seeds can be split over
    # several runs or machines; every row is keyed by its own seed, so the rows join into one report.
    first_seed: int = 0
    # Sized so the default (4 feature sets + 2 calibration rows, 3 seeds) fits in 2 hours on 2 CPU cores
    # with 2 checkpoints and 2 fitting processes, measured on 2026-12-25: docs/eval.md.
    screen: int = 3  # scenes per checkpoint, shared by checkpoints and feature sets
    fresh: int = 15  # scenes for the chosen checkpoint
    horizon: int | None = None  # None: HORIZON_FACTOR x the longest demo, at most HORIZON_CAP
    envs: int = 8  # environments stepped in lockstep
    # Processes that fit a seed's policies side by side (1: in this one). A fit is one torch thread,
    # so on 2 cores 2 halve the training's wall time, with the same weights (tested).
    train_workers: int = 2
    # Added to both scene bases: a confirmation run on scenes no earlier run (or choice) has seen.
    scene_offset: int = 0
    with_state: bool = True
    train: TrainSettings = field(default_factory=TrainSettings)
    # Visual shifts (pipeline/builtin/shifts.py): the chosen checkpoint is also rolled out on the same
    # fresh scenes under each, so every shifted episode has its in-distribution twin (a paired test).
    shifts: tuple[str, ...] = ()
    shift_strength: float = 1.0

    @property
    def seed_range(self) -> range:
        return range(self.first_seed, self.first_seed + self.seeds)

    @classmethod
    def quick(cls, **kw: Any) -> Protocol:
        """One seed, one checkpoint at 5k steps (so no screening), 8 fresh scenes: a smoke check
        in under 20 minutes (docs/eval.md, "Expected times")."""
        base = cls(seeds=1, screen=2, fresh=8, train=TrainSettings(steps=5000, checkpoints=1))
        return dataclasses.replace(base, **kw)

    @property
    def screened(self) -> bool:
        """Whether the checkpoints are screened: with one there is nothing to choose, so none is."""
        return self.train.checkpoints > 1

    @property
    def screen_episodes_per_row(self) -> int:
        """Screening episodes of a row (feature set and seed), over all its checkpoints. A row's
        `SeedResult.screen_episodes` is per checkpoint."""
        return len(self.train.checkpoint_steps()) * self.screen if self.screened else 0

    def check(self) -> None:
        if min(self.seeds, self.screen, self.fresh, self.envs, self.train_workers) < 1 or (
            self.demos is not None and self.demos < 1
        ):
            raise ConfigError(
                "eval-bc: demos, seeds, screen and fresh episodes, envs and train workers must be >= 1"
            )
        if self.train.steps < 1 or self.train.checkpoints < 1:
            raise ConfigError("eval-bc: --train-steps and --checkpoints must be >= 1")
        if self.first_seed < 0:
            raise ConfigError(f"eval-bc: --first-seed must be >= 0, got {self.first_seed}")
        last = self.first_seed + self.seeds
        if not 0 <= self.scene_offset <= FRESH_BASE - SCREEN_BASE - last:
            raise ConfigError(
                f"eval-bc: --scene-offset must be in 0..{FRESH_BASE - SCREEN_BASE - last} with seeds "
                f"{self.first_seed}..{last - 1}, so screening and fresh scenes never overlap; "
                f"got {self.scene_offset}"
            )
        if self.horizon is not None and not 1 <= self.horizon <= HORIZON_CAP:
            raise ConfigError(f"eval-bc: horizon must be in 1..{HORIZON_CAP}, got {self.horizon}")
        if not 0 < self.shift_strength <= 1:
            raise ConfigError(f"eval-bc: --shift-strength must be in (0, 1], got {self.shift_strength}")
        if self.shifts:
            from pipeline.builtin.errors import BuiltinError
            from pipeline.builtin.shifts import parse_shifts

            try:
                parse_shifts(self.shifts)
            except BuiltinError as e:
                raise ConfigError(f"eval-bc: {e}") from None


@dataclass
class SeedResult:
    feature_set: str
    seed: int
    checkpoint_steps: list[int]
    screen_successes: list[int]  # per checkpoint, on the same `screen` scenes
    screen_episodes: int
    chosen_step: int
    fresh_successes: int
    fresh_episodes: int
    success_steps: list[int]  # steps to success of the fresh successes
    train_loss: float  # of the chosen checkpoint
    seconds_per_step: float
    # per shift: the fresh scenes' outcomes under it, in scene order (paired with fresh_outcomes)
    shift_outcomes: dict[str, list[bool]] = field(default_factory=dict)
    fresh_outcomes: list[bool] = field(default_factory=list)

    @property
    def best_screen(self) -> int:
        return max(self.screen_successes, default=0)

    @property
    def fresh_rate(self) -> float:
        return self.fresh_successes / self.fresh_episodes


@dataclass
class BCReport:
    dataset: str
    store: Path
    protocol: Protocol
    demos: int
    horizon: int
    results: list[SeedResult] = field(default_factory=list)
    seconds: float = 0.0
    seconds_pipeline: float = 0.0
    seconds_train: float = 0.0
    cpu_seconds: float = 0.0  # CPU time of every thread and fitting process: wall times swing with load
    rows_reused: int = 0  # (feature set, seed) rows an earlier run had finished

    def feature_sets(self) -> list[str]:
        return list(dict.fromkeys(r.feature_set for r in self.results))

    def of(self, feature_set: str) -> list[SeedResult]:
        return [r for r in self.results if r.feature_set == feature_set]

    def fresh(self, feature_set: str) -> tuple[float, float, float]:
        """(rate, low, high) in percent: pooled fresh successes with the Wilson 95% interval."""
        rs = self.of(feature_set)
        k, n = sum(r.fresh_successes for r in rs), sum(r.fresh_episodes for r in rs)
        lo, hi = wilson(k, n)
        return 100 * k / max(1, n), 100 * lo, 100 * hi

    def outcomes(self, feature_set: str, shift: str | None) -> list[bool]:
        """Fresh-scene outcomes in (seed, scene) order, in distribution (None) or under a shift
        ("pooled": every shift, one after another): paired across feature sets."""
        out: list[bool] = []
        for r in sorted(self.of(feature_set), key=lambda r: r.seed):
            if shift is None:
                out += r.fresh_outcomes
            elif shift == "pooled":
                out += [o for n in self.protocol.shifts for o in r.shift_outcomes.get(n, [])]
            else:
                out += r.shift_outcomes.get(shift, [])
        return out

    def rate(self, feature_set: str, shift: str | None) -> tuple[float, float, float, int]:
        """(rate, low, high) in percent with the Wilson 95% interval, and the episode count."""
        o = self.outcomes(feature_set, shift)
        lo, hi = wilson(sum(o), len(o))
        return 100 * sum(o) / max(1, len(o)), 100 * lo, 100 * hi, len(o)

    def shift_table(self) -> str:
        """Fresh-scene success per feature set: in distribution, per shift and pooled, side by side;
        then SOFT's best set against the best flat set on the pooled shifts (paired exact test)."""
        shifts = [None, *self.protocol.shifts, "pooled"]
        head = ["feature set", *("in distribution" if s is None else s for s in shifts)]
        rows = [tuple(head)]
        for fs in self.feature_sets():
            cells = []
            for s in shifts:
                rate, lo, hi, n = self.rate(fs, s)
                cells.append(f"{rate:.0f} [{lo:.0f}, {hi:.0f}]" if n else "-")
            rows.append((fs, *cells))
        lines = [
            f"Under visual shifts (strength {self.protocol.shift_strength:g}; the chosen checkpoint, the same "
            "fresh scenes as in distribution): success % [Wilson 95% CI]",
            *aligned(rows),
        ]
        soft = [f for f in self.feature_sets() if f.startswith("soft")]
        flat = [f for f in self.feature_sets() if f.startswith("flat")]
        if soft and flat:
            best_soft = max(soft, key=lambda f: self.rate(f, "pooled")[0])
            best_flat = max(flat, key=lambda f: self.rate(f, "pooled")[0])
            a, b = self.outcomes(best_soft, "pooled"), self.outcomes(best_flat, "pooled")
            only_a, only_b, p = mcnemar_exact(a, b)
            lines.append(
                f"pooled shifts: {best_soft} {self.rate(best_soft, 'pooled')[0]:.1f}% vs {best_flat} "
                f"{self.rate(best_flat, 'pooled')[0]:.1f}% over {len(a)} paired episodes; only {best_soft} "
                f"won {only_a}, only {best_flat} won {only_b}; exact McNemar p = {p:.3g}"
            )
        return "\n".join(lines)

    def best_of_checkpoints(self, feature_set: str) -> tuple[float, float, float]:
        rs = self.of(feature_set)
        k, n = sum(r.best_screen for r in rs), sum(r.screen_episodes for r in rs)
        lo, hi = wilson(k, n)
        return 100 * k / max(1, n), 100 * lo, 100 * hi

    def table(self) -> str:
        p = self.protocol
        rows = [
            (
                "feature set",
                "fresh scenes %",
                "95% CI",
                "per seed",
                "best-of-ckpt %",
                "chosen step",
                "steps to success (median, max)",
                "s/step",
            )
        ]
        sets = self.feature_sets()
        for fs in sets:
            if fs in CALIBRATION_SETS and fs == next(s for s in sets if s in CALIBRATION_SETS):
                rows.append(("calibration:", "", "", "", "", "", "", ""))
            rs = self.of(fs)
            rate, lo, hi = self.fresh(fs)
            best, _, _ = self.best_of_checkpoints(fs)
            screened = sum(r.screen_episodes for r in rs) > 0
            steps = [s for r in rs for s in r.success_steps]
            rows.append(
                (
                    fs,
                    f"{rate:.1f}",
                    f"[{lo:.1f}, {hi:.1f}]",
                    "/".join(f"{100 * r.fresh_rate:.0f}" for r in rs),
                    f"{best:.1f}" if screened else "-",
                    "/".join(str(r.chosen_step) for r in rs),
                    f"{np.median(steps):.0f}, {max(steps)}" if steps else "-",
                    f"{np.mean([r.seconds_per_step for r in rs]):.3f}",
                )
            )
        seeds = len({r.seed for r in self.results})
        lines = [
            f"Behaviour cloning, {self.dataset}: {self.demos} demos, {seeds} seed(s); per seed "
            + (
                f"{len(p.train.checkpoint_steps())} checkpoints x {p.screen} shared scenes, then the best on "
                if p.screened
                else "one checkpoint (nothing to screen) on "
            )
            + f"{p.fresh} fresh scenes; horizon {self.horizon} steps; input: feature"
            f"{' + state' if p.with_state else ''}",
            *aligned(rows),
            "fresh scenes % = successes of the chosen checkpoint on scenes it was not chosen on (unbiased); "
            "95% CI = Wilson, pooled over seeds;",
            "best-of-ckpt % = the best checkpoint's rate on the screening scenes (as R3M/the paper report; "
            "biased upwards by the choice).",
        ]
        oracle = self.of("oracle")
        if oracle and self.fresh("oracle")[0] < 80:
            lines.append(
                f"WARNING: the oracle-state policy succeeds only {self.fresh('oracle')[0]:.0f}% of the time: "
                "the harness (horizon, training, simulator) is broken, these rates say little about the features"
            )
        if p.shifts:
            lines.append(self.shift_table())
        lines.append(
            f"wall time: pipeline {self.seconds_pipeline:.0f} s, training {self.seconds_train:.0f} s, "
            f"total {self.seconds:.0f} s; CPU {self.cpu_seconds:.0f} s"
            + (f"; {self.rows_reused} finished row(s) reused from earlier runs" if self.rows_reused else "")
        )
        return "\n".join(lines)


# --- training data ------------------------------------------------------------------------------


def object_states(config: Any, n_frames: int, episode_index: np.ndarray) -> np.ndarray:
    """Per store frame, the simulator's object state from the dataset's GT sidecar (oracle input)."""
    from pipeline.builtin.writer import GT_STORE, read_object_states

    root = config.dataset.settings.get("root")
    path = Path(str(root)).expanduser() / GT_STORE
    try:
        arr, eps = read_object_states(Path(str(root)))
    except (FileNotFoundError, KeyError) as e:
        raise ConfigError(
            f"eval-bc: {path} has no object_state (the oracle's input; {type(e).__name__}); the dataset was "
            f"generated by an older version: `soft data --dataset {config.dataset.name} --force`"
        ) from None
    if len(arr) != n_frames or not np.array_equal(eps, episode_index):
        raise ConfigError(
            f"eval-bc: {path} holds {len(arr)} frames, the store {n_frames}, or their episodes differ; "
            "the oracle needs the store to hold the whole dataset in order"
        )
    return np.asarray(arr, np.float32)


@dataclass
class TrainingData:
    """Per frame, everything a policy may read, and the action."""

    action: np.ndarray
    state: np.ndarray
    objects: np.ndarray
    # flattened to (frames, values); a token set's (bc_inputs.TOKEN_SETS) stay on disk (bc_tokens)
    features: dict[str, np.ndarray | TokenTable]
    shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)  # per frame, before flattening

    def select(self, rows: np.ndarray) -> TrainingData:
        return TrainingData(
            self.action[rows],
            self.state[rows],
            self.objects[rows],
            {n: f.select(rows) if isinstance(f, TokenTable) else f[rows] for n, f in self.features.items()},
            self.shapes,
        )

    def only(self, feature_set: str) -> TrainingData:
        """The frames with one feature set's features: what a fit of that set reads."""
        keep = {n: f for n, f in self.features.items() if n == feature_set}
        return dataclasses.replace(self, features=keep)

    def inputs(self, feature_set: str, with_state: bool) -> np.ndarray | TokenInputs:
        features = self.features.get(feature_set)
        if isinstance(features, TokenTable):  # policy_input's columns, a minibatch at a time
            return TokenInputs(features, self.state if with_state else None)
        return policy_input(feature_set, with_state, self.state, self.objects, features)


def policy_input(
    feature_set: str,
    with_state: bool,
    state: np.ndarray,
    objects: np.ndarray,
    features: np.ndarray | None,
) -> np.ndarray:
    """A policy's (frames, D) input: one rule for the demos it is trained on and the frames it acts on."""
    if feature_set == "blind":
        return state
    if feature_set == "oracle":
        return np.concatenate([state, objects], 1)
    assert features is not None, feature_set
    return np.concatenate([features, state], 1) if with_state else features


def fit_policies(
    name: str, data: TrainingData, seed: int, protocol: Protocol, slots: int
) -> list[Checkpoint]:
    """The policy's checkpoints for one feature set and seed. A fitted set (bc_inputs.FITTED_SETS)
    first fits its projection on these training frames, and its checkpoints apply it; a token set
    (bc_inputs.TOKEN_SETS) trains an attention-pooling policy over its (N, D) tokens."""
    x = data.inputs(name, protocol.with_state)
    if name in TOKEN_SETS:
        tokens, dim = data.shapes[name]
        model = functools.partial(AttentionPoolPolicy, tokens=tokens, dim=dim)
        return train_policy(x, data.action, seed, protocol.train, model=model)
    if name not in FITTED_SETS:
        return train_policy(x, data.action, seed, protocol.train)
    raw = data.features[name]
    projection = SlotProjection.fit(raw, slots)
    projected = np.concatenate([projection.transform(raw), x[:, raw.shape[1] :]], 1)
    ckpts = train_policy(projected, data.action, seed, protocol.train)
    return [Checkpoint(c.step, ProjectedPolicy(projection, c.policy, raw.shape[1]), c.loss) for c in ckpts]


class PolicyFits:
    """Fits a seed's policies, side by side in `workers` processes when there is more than one.

    The processes are started ("spawn": no thread state is forked from a process that runs torch) at
    the first seed with two policies to fit, and kept for the later seeds. Each fit seeds torch and
    numpy itself and runs one torch thread, so a worker gives the weights this process would.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.pool: ProcessPoolExecutor | None = None

    def fit(
        self, names: Sequence[str], data: TrainingData, seed: int, protocol: Protocol, slots: int
    ) -> Iterator[tuple[str, list[Checkpoint]]]:
        """(name, checkpoints) of each of `names`, in that order, as each finishes."""
        if self.workers < 2 or len(names) < 2:
            for name in names:
                yield name, fit_policies(name, data, seed, protocol, slots)
            return
        if self.pool is None:
            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        futures = [
            self.pool.submit(fit_policies, name, data.only(name), seed, protocol, slots) for name in names
        ]
        try:
            for name, future in zip(names, futures, strict=True):
                try:
                    fitted = future.result()
                except BrokenProcessPool as e:  # killed (out of memory?): no traceback comes back
                    raise RuntimeError(
                        f"eval-bc: the process fitting {name} (seed {seed}) ended abruptly ({e}); "
                        "--train-workers 1 fits in this process"
                    ) from e
                yield name, fitted
        finally:
            for future in futures:
                future.cancel()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def store_data(
    fs: Any, config: Any, feature_sets: Sequence[str], tokens_dir: Path | None = None, progress: bool = False
) -> TrainingData:
    """Every frame's policy inputs and actions, read from the store once per evaluation. A token
    set's patch tokens are copied into `tokens_dir` (bc_tokens) instead of memory."""
    objects = np.zeros((fs.n_frames, 0), np.float32)
    if "oracle" in feature_sets:
        objects = object_states(config, fs.n_frames, np.asarray(fs.array("frames/episode_index")))
    features: dict[str, np.ndarray | TokenTable] = {}
    shapes: dict[str, tuple[int, ...]] = {}
    for name in (n for n in feature_sets if n not in CALIBRATION_SETS):
        source = SOURCES.get(name, name)
        if name in TOKEN_SETS:
            if tokens_dir is None:
                raise ValueError(f"store_data: {name} needs a directory for its tokens (tokens_dir)")
            features[name] = store_tokens(fs, fs.array_name(source), tokens_dir / f"{name}.npy", progress)
            shapes[name] = features[name].frame_shape
        else:
            a = fs.array(source)
            features[name], shapes[name] = (
                np.asarray(a, np.float32).reshape(fs.n_frames, -1),
                tuple(a.shape[1:]),
            )
    return TrainingData(
        action=np.asarray(fs.array("frames/action"), np.float32),
        state=np.asarray(fs.array("frames/state"), np.float32),
        objects=objects,
        features=features,
        shapes=shapes,
    )


def store_tokens(fs: Any, name: str, path: Path, progress: bool) -> TokenTable:
    """Every frame of store array `name` copied to `path`, a block at a time, with a progress bar."""
    from tqdm.auto import tqdm

    with tqdm(
        total=fs.n_frames, unit="frame", desc=f"tokens {name}", disable=not progress, leave=False
    ) as bar:
        return TokenTable.write(path, fs.n_frames, lambda a, b: fs.rows(name, np.arange(a, b)), bar.update)


def episode_rows(fs: Any, episodes: Sequence[int]) -> np.ndarray:
    """Store rows of the given episodes, in that order."""
    pos = {int(e): i for i, e in enumerate(fs.episode_ids)}
    return np.concatenate([np.arange(fs.episode_from[pos[e]], fs.episode_to[pos[e]]) for e in episodes])


def rollout_inputs(
    store: Path, feature_sets: Sequence[str], with_state: bool, overrides: Sequence[str]
) -> tuple[BatchInputs, dict[str, tuple[str, ...]]]:
    """The rollout inputs of every feature set for a batch that mixes them, and per set the store
    stages it is computed from: ingest (the demos' states and actions) for the calibration rows, and
    the online walk's stages otherwise. The image sets share their walk over the whole batch
    (`OnlineFeatureSets`: one backbone forward for all)."""
    from pipeline.consumers.online import OnlineFeatureSets

    image_sets = {n: SOURCES.get(n, n) for n in feature_sets if n not in CALIBRATION_SETS}
    online = OnlineFeatureSets(store, image_sets, overrides=overrides) if image_sets else None
    stages = {
        n: (INGEST,)
        if online is None or n not in image_sets
        else tuple(sorted({INGEST, *online.online[n].stage_names}))
        for n in feature_sets
    }

    def inputs(
        rows: Mapping[str, np.ndarray], images: np.ndarray, states: np.ndarray, objects: np.ndarray
    ) -> dict[str, tuple[np.ndarray, float]]:
        wanted = {n: r for n, r in rows.items() if n in image_sets}
        computed = online.vectors(wanted, images, state=states) if online and wanted else {}
        out: dict[str, tuple[np.ndarray, float]] = {}
        for n, r in rows.items():
            v, seconds = computed.get(n, (None, 0.0))
            v = None if v is None else v.reshape(len(r), -1).astype(np.float32)
            out[n] = (policy_input(n, with_state, states[r], objects[r], v), seconds)
        return out

    return inputs, stages


def row_stages(recorded: dict[str, Any], names: Sequence[str]) -> dict[str, str | None]:
    """The fingerprints of the stages a row is computed from, out of the store's run record
    (root attribute ``stages``). Only the fingerprint: the record's status says what the last run
    did (fresh, recomputed), and a stage the feature set does not read changes nothing in its row."""
    return {n: (recorded.get(n) or {}).get("fingerprint") for n in sorted(names)}


# --- evaluation ---------------------------------------------------------------------------------


def default_horizon(lengths: np.ndarray) -> int:
    return int(min(HORIZON_CAP, HORIZON_FACTOR * int(lengths.max())))


class SeedRun:
    """Every feature set of one seed, rolled out together (`run_lockstep`): screening every
    checkpoint on the shared scenes, then the best one on fresh scenes, under each shift too. A set
    whose screening is done queues its fresh scenes at once, and a set whose fresh scenes are done is
    handed to `finished` at once (its row saved), so a kill loses only the rows still running. Sets
    run in the order given: an environment takes the first set's waiting episodes first."""

    def __init__(
        self,
        seed: int,
        checkpoints: Mapping[str, list[Checkpoint]],
        protocol: Protocol,
        log: Callable[[str, Outcome], None],
        finished: Callable[[SeedResult], None],
    ) -> None:
        self.seed, self.checkpoints, self.protocol = seed, checkpoints, protocol
        self.log, self.finished = log, finished
        self.rank = {n: i for i, n in enumerate(checkpoints)}
        self.screen_base, self.fresh_base = (
            b + protocol.scene_offset + seed for b in (SCREEN_BASE, FRESH_BASE)
        )
        self.outcomes: dict[str, list[Outcome]] = {n: [] for n in checkpoints}
        self.waiting = dict.fromkeys(checkpoints, protocol.screen_episodes_per_row)
        self.chosen: dict[str, Checkpoint] = {}

    def jobs(self) -> list[Job]:
        """Every set's screening episodes; with one checkpoint (nothing to choose), its fresh ones."""
        if not self.protocol.screened:
            return [j for n, ckpts in self.checkpoints.items() for j in self.fresh_jobs(n, ckpts[-1])]
        return [
            Job(("screen", c.step), c.policy, Scene(self.screen_base, e), n, self.rank[n])
            for n, ckpts in self.checkpoints.items()
            for e in range(self.protocol.screen)
            for c in ckpts
        ]

    def fresh_jobs(self, name: str, chosen: Checkpoint) -> list[Job]:
        """The chosen checkpoint's fresh scenes, unshifted and under each shift."""
        self.chosen[name] = chosen
        p = self.protocol
        fresh = [
            Job(
                ("fresh", chosen.step, shift),
                chosen.policy,
                Scene(self.fresh_base, e, shift),
                name,
                self.rank[name],
            )
            for shift in (None, *p.shifts)
            for e in range(p.fresh)
        ]
        self.waiting[name] = len(fresh)
        return fresh

    def run(self, envs: Sequence[RolloutEnv], inputs: BatchInputs) -> None:
        run_lockstep(envs, self.jobs(), inputs, self.done)

    def done(self, o: Outcome) -> list[Job]:
        name = o.job.inputs
        self.log(name, o)
        self.outcomes[name].append(o)
        self.waiting[name] -= 1
        if self.waiting[name]:
            return []
        if name in self.chosen:
            self.finished(self.result(name))
            return []
        wins = self.wins(name)
        return self.fresh_jobs(name, max(self.checkpoints[name], key=lambda c: (wins[c.step], c.step)))

    def wins(self, name: str) -> dict[int, int]:
        return {
            c.step: sum(o.success for o in self.outcomes[name] if o.job.key == ("screen", c.step))
            for c in self.checkpoints[name]
        }

    def result(self, name: str) -> SeedResult:
        done = self.outcomes[name]
        wins, chosen = self.wins(name), self.chosen[name]
        by_scene = {
            (o.job.scene.shift, o.job.scene.index): o.success for o in done if o.job.key[0] == "fresh"
        }
        fresh = [o for o in done if o.job.key[0] == "fresh" and o.job.scene.shift is None]
        steps = sum(o.steps for o in done)
        return SeedResult(
            feature_set=name,
            seed=self.seed,
            checkpoint_steps=[c.step for c in self.checkpoints[name]],
            screen_successes=[wins[c.step] for c in self.checkpoints[name]] if self.protocol.screened else [],
            screen_episodes=self.protocol.screen if self.protocol.screened else 0,
            chosen_step=chosen.step,
            fresh_successes=sum(o.success for o in fresh),
            fresh_episodes=self.protocol.fresh,
            success_steps=sorted(o.steps for o in fresh if o.success),
            train_loss=chosen.loss,
            seconds_per_step=sum(o.seconds for o in done) / max(1, steps),
            shift_outcomes={
                n: [by_scene[(n, e)] for e in range(self.protocol.fresh)] for n in self.protocol.shifts
            },
            fresh_outcomes=[by_scene[(None, e)] for e in range(self.protocol.fresh)],
        )


# --- finished rows on disk: a killed or time-limited suite carries on where it stopped ------------

ROWS_DIR = "rows"
ROW_VERSION = 2  # bump when a row's meaning changes (what is measured, how scenes are drawn)


def row_key(
    dataset: str,
    stages: dict[str, str | None],
    protocol: Protocol,
    demos: int,
    horizon: int,
    feature_set: str,
    seed: int,
) -> str:
    """Everything that defines one (feature set, seed) row: the dataset, the fingerprints of the
    stages its input is computed from (`row_stages`), the protocol (not `seeds` and `first_seed`,
    which only say which rows, nor `envs` and `train_workers`, which only batch the same episodes and
    spread the same fits over processes), the demos and the horizon."""
    import hashlib
    import json

    spec = dataclasses.asdict(protocol)
    for which_rows in ("seeds", "first_seed", "envs", "train_workers"):
        spec.pop(which_rows)
    spec.update(demos=demos, horizon=horizon)
    body = {
        "version": ROW_VERSION,
        "dataset": dataset,
        "stages": dict(sorted(stages.items())),
        "protocol": spec,
        "feature_set": feature_set,
        "seed": seed,
        "projection": {"components": COMPONENTS} if feature_set in FITTED_SETS else None,
    }
    if feature_set in TOKEN_SETS:  # only there: the keys of every other row stay what they were
        body["pool"] = {"queries": POOL_QUERIES, "head_width": POOL_HEAD_WIDTH}
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=list).encode()).hexdigest()[:16]


def row_path(out_dir: Path, key: str) -> Path:
    return out_dir / ROWS_DIR / f"{key}.json"


def save_row(out_dir: Path, key: str, result: SeedResult) -> None:
    """One finished row, written to a temporary name and renamed: a kill leaves no half row."""
    import json

    path = row_path(out_dir, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"key": key, **dataclasses.asdict(result)}, indent=1))
    tmp.replace(path)


def load_row(out_dir: Path, key: str) -> SeedResult | None:
    import json

    path = row_path(out_dir, key)
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text())
        raw.pop("key", None)
        return SeedResult(**raw)
    except (ValueError, TypeError) as e:  # unreadable: computed again
        print(f"eval-bc: ignoring unreadable row {path} ({e})")
        return None


def eval_bc(
    dataset: str,
    *,
    store: Path | None = None,
    protocol: Protocol | None = None,
    feature_sets: Sequence[str] = DEFAULT_SETS,
    calibration: bool = True,
    overrides: Sequence[str] = (),
    out_dir: Path | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> BCReport:
    """Train and roll out BC policies per feature set and seed; print, save CSVs and a plot."""
    from tqdm.auto import tqdm

    from pipeline.consumers.loader import FeatureStore
    from pipeline.engine.config import build_config
    from pipeline.engine.registry import all_stages

    t0, cpu0 = time.perf_counter(), cpu_seconds()
    protocol = protocol or Protocol()
    protocol.check()
    config = build_config(dataset, list(all_stages()), list(overrides))
    simulator = simulator_for(config.dataset)  # before any work: a dataset without a simulator fails here
    sets = list(dict.fromkeys([*feature_sets, *(CALIBRATION_SETS if calibration else ())]))
    if not sets:
        raise ConfigError("eval-bc: no feature sets to evaluate")
    # token sets read the backbone's patch tokens, which the default retention drops
    retention = "all" if any(n in TOKEN_SETS for n in sets) else None
    store = up_to_date_store(config, store, progress=progress, echo=echo, retention=retention)
    t_pipe = time.perf_counter() - t0
    fs = FeatureStore(store)
    for name in sets:
        if name not in CALIBRATION_SETS:
            fs.array_name(SOURCES.get(name, name))  # LoaderError listing what is present
    demos = protocol.demos or DEFAULT_DEMOS[simulator]
    if demos > len(fs.episode_ids):
        raise ConfigError(
            f"eval-bc: {demos} demos asked for but store {store} has {len(fs.episode_ids)} episodes; "
            "generate more (--set episodes=N) or lower --demos"
        )
    horizon = protocol.horizon or default_horizon(fs.episode_to - fs.episode_from)
    report = BCReport(dataset, store, protocol, demos, horizon, seconds_pipeline=t_pipe)
    # stage overrides reach the online features too: execution-only ones (attend.backbone.device=cuda)
    # change how they run, result-defining ones must equal the store's (OnlineFeatures checks)
    online_overrides = [o for o in overrides if o.split(".", 1)[0].strip() in config.stage_params]
    inputs, input_stages = rollout_inputs(store, sets, protocol.with_state, online_overrides)
    out_dir = out_dir or EVAL_DIR / dataset
    out_dir.mkdir(parents=True, exist_ok=True)
    per_set = protocol.screen_episodes_per_row + protocol.fresh * (1 + len(protocol.shifts))
    echo(
        f"eval-bc {dataset}: {len(sets)} feature sets x seeds {protocol.first_seed}..{protocol.seed_range[-1]} x "
        f"{per_set} episodes "
        f"(horizon {horizon}, {protocol.envs} environments in lockstep"
        + (f", scene bases shifted by {protocol.scene_offset})" if protocol.scene_offset else ")")
    )
    envs = [
        RolloutEnv(simulator, horizon, protocol.shift_strength) for _ in range(min(protocol.envs, per_set))
    ]
    recorded = dict(fs.attrs.get("stages", {}))  # the snapshot fs reads (Icechunk too)
    fingerprints = {n: row_stages(recorded, input_stages[n]) for n in sets}
    keys = {
        (n, seed): row_key(dataset, fingerprints[n], protocol, demos, horizon, n, seed)
        for n in sets
        for seed in protocol.seed_range
    }
    done_rows = {k: load_row(out_dir, key) for k, key in keys.items()}  # finished by an earlier run
    # a set whose every row is finished is not read (a resumed suite does not copy its tokens again)
    to_read = [n for n in sets if any(done_rows[n, seed] is None for seed in protocol.seed_range)]
    episodes_csv = out_dir / "bc_episodes.csv"
    fresh_log = not episodes_csv.exists()
    # appended to: a resumed run keeps the episodes of the rows it reuses; `row` names the row.
    # Token sets train on patch tokens copied to disk, removed at the end (bc_tokens).
    with (
        episodes_csv.open("a", newline="") as log_file,
        token_dir(out_dir, any(n in TOKEN_SETS for n in to_read)) as tokens_dir,
    ):
        log_w = csv.writer(log_file)
        if fresh_log:
            log_w.writerow(
                [
                    "row",
                    "feature_set",
                    "seed",
                    "phase",
                    "checkpoint_step",
                    "scene_base",
                    "scene",
                    "shift",
                    "success",
                    "steps",
                    "seconds",
                ]
            )
        all_frames = store_data(fs, config, to_read, tokens_dir, progress)
        bound_slots = (
            np.asarray(fs.array("bind/present")).shape[1] if any(n in FITTED_SETS for n in sets) else 0
        )
        bar = tqdm(
            total=len(sets) * protocol.seeds * per_set, unit="ep", desc="eval-bc", disable=not progress
        )
        seed_now, row_of = [0], {}
        fits = PolicyFits(protocol.train_workers)

        def log(name: str, o: Outcome) -> None:
            phase, step = o.job.key[:2]
            scene = o.job.scene
            row = [
                row_of[name],
                name,
                seed_now[0],
                phase,
                step,
                scene.base,
                scene.index,
                scene.shift or "",
                int(o.success),
                o.steps,
            ]
            log_w.writerow([*row, f"{o.seconds:.2f}"])
            log_file.flush()
            bar.update(1)
            bar.set_postfix_str(f"{name} seed {seed_now[0]} {phase}")

        def finished(r: SeedResult) -> None:
            save_row(out_dir, row_of[r.feature_set], r)
            report.results.append(r)
            screening = (
                f"screening {r.screen_successes}/{r.screen_episodes} at steps {r.checkpoint_steps}; "
                if r.screen_episodes
                else ""
            )
            bar.write(
                f"{r.feature_set} seed {r.seed}: {screening}step {r.chosen_step} on fresh scenes "
                f"{r.fresh_successes}/{r.fresh_episodes}"
            )

        try:
            for seed in protocol.seed_range:
                seed_now[0] = seed
                chosen = [int(e) for e in np.random.default_rng(seed).permutation(fs.episode_ids)[:demos]]
                data = all_frames.select(episode_rows(fs, chosen))
                checkpoints: dict[str, list[Checkpoint]] = {}
                to_fit = []
                for name in sets:
                    key, done = keys[name, seed], done_rows[name, seed]
                    if done is not None:  # finished by an earlier run with the same definition
                        report.results.append(done)
                        report.rows_reused += 1
                        bar.update(per_set)
                        bar.write(
                            f"{name} seed {seed}: reused the finished row {row_path(out_dir, key).name}"
                        )
                        continue
                    row_of[name] = key
                    to_fit.append(name)
                t1 = time.perf_counter()
                for name, fitted in fits.fit(to_fit, data, seed, protocol, bound_slots):
                    checkpoints[name] = fitted
                    bar.write(
                        f"{name} seed {seed}: trained on {len(data.action)} frames of episodes {chosen}; loss "
                        + ", ".join(f"{c.step}: {c.loss:.4f}" for c in fitted)
                    )
                report.seconds_train += time.perf_counter() - t1
                if checkpoints:
                    SeedRun(seed, checkpoints, protocol, log, finished).run(envs, inputs)
        finally:
            bar.close()
            fits.close()
            for env in envs:
                env.close()
    report.results.sort(key=lambda r: (r.seed, sets.index(r.feature_set)))  # sets finish in any order
    report.seconds = time.perf_counter() - t0
    report.cpu_seconds = cpu_seconds() - cpu0  # the fitting processes' too: they have ended
    csv_path, png_path = write_outputs(report, out_dir)
    echo(report.table())
    echo(f"wrote {csv_path}, {out_dir / 'bc_episodes.csv'} and {png_path}")
    return report


def cpu_seconds() -> float:
    """CPU seconds of this process and of its ended children (the fitting processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def write_outputs(report: BCReport, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / "bc.csv", out_dir / "bc.png"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                *("dataset", "feature_set", "seed", "demos", "horizon", "with_state", "checkpoint_steps"),
                *("screen_successes", "screen_episodes", "chosen_step", "fresh_successes", "fresh_episodes"),
                *("fresh_rate", "median_steps_to_success", "train_loss", "seconds_per_step"),
            ]
        )
        for r in report.results:
            w.writerow(
                [
                    *(report.dataset, r.feature_set, r.seed, report.demos, report.horizon),
                    *(report.protocol.with_state, " ".join(map(str, r.checkpoint_steps))),
                    *(" ".join(map(str, r.screen_successes)), r.screen_episodes, r.chosen_step),
                    *(r.fresh_successes, r.fresh_episodes, f"{r.fresh_rate:.4f}"),
                    f"{np.median(r.success_steps):.0f}" if r.success_steps else "",
                    *(f"{r.train_loss:.5f}", f"{r.seconds_per_step:.4f}"),
                ]
            )
    if report.protocol.shifts:
        with (out_dir / "bc_shifts.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["dataset", "feature_set", "seed", "shift", "strength", "successes", "episodes"])
            for r in report.results:
                for shift in (None, *report.protocol.shifts):
                    o = r.fresh_outcomes if shift is None else r.shift_outcomes[shift]
                    w.writerow(
                        [
                            report.dataset,
                            r.feature_set,
                            r.seed,
                            shift or "none",
                            report.protocol.shift_strength,
                            sum(o),
                            len(o),
                        ]
                    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = report.feature_sets()
    fig, ax = plt.subplots(figsize=(1.2 * len(sets) + 2, 3.5))
    for i, fs in enumerate(sets):
        rate, lo, hi = report.fresh(fs)
        best, _, _ = report.best_of_checkpoints(fs)
        ax.bar(i, rate, color="tab:gray" if fs in CALIBRATION_SETS else "tab:blue")
        ax.errorbar(i, rate, yerr=[[max(0.0, rate - lo)], [max(0.0, hi - rate)]], color="k", capsize=4)
        ax.plot(i, best, "r_", markersize=18, label="best of checkpoints" if i == 0 else None)
    ax.set_xticks(range(len(sets)), sets)
    ax.set_ylabel("success on fresh scenes (%)")
    ax.set_ylim(0, 102)
    seeds = len({r.seed for r in report.results})
    ax.set_title(f"{report.dataset}: {report.demos} demos, {seeds} seed(s), 95% Wilson CI", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path
