"""`soft eval-bc`: behaviour cloning on a feature set, rolled out in the simulator (paper Table II).

For each seed and feature set (``soft`` = bind/vector, ``flat_cls``,
``flat_pool``): an MLP policy ``a = g_phi(feature)`` (paper eq. 2; with
``with_state`` the proprioceptive state is appended, as R3M/LIV evaluations do)
is trained with squared-error loss on `demos` demonstrations of the store
(a seeded draw of episodes), then rolled out for `episodes` episodes in the
same simulator the dataset was generated with. Every step's observation goes
through `pipeline.online.OnlineFeatures`: the stage code of the runner, one
frame at a time, with the store's configuration and fit state (background
reference keys, bind reference slots); ``soft`` leaves out the CRF (refine),
which ``bind/vector`` does not depend on.

Evaluation scenes never repeat the demonstrations': mw_hammer episode e of seed
s draws the hammer with ``rng((1000 + s, e))`` (the dataset used ``rng((seed, e))``
with seed 0), sim_pickupcup likewise with ``SeedSequence((1000 + s, e))``.

Success rate per seed = successes / episodes; the table gives the mean over
seeds with its standard error (std over seeds / sqrt(seeds); with one seed the
binomial standard error sqrt(p(1-p)/episodes)). ``curve`` adds success vs the
number of demonstrations (e.g. 1, 5, 10). Outputs under data/eval/<dataset>/:
bc.csv (one row per feature set, demos, seed), bc.png.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import ConfigError, DatasetEntry
from pipeline.eval_common import up_to_date_store
from pipeline.tables import aligned

EVAL_SEED_BASE = 1000
DEFAULT_SETS = ("soft", "flat_cls", "flat_pool")
EVAL_DIR = Path("data/eval")
# generator of a built-in dataset -> the simulator its demonstrations came from
ROLLOUT_GENERATORS = {
    "mw_hammer": "mw_hammer",
    "mw_hammer_mcap": "mw_hammer",
    "sim_pickupcup": "sim_pickupcup",
}
# feature set -> stages the online computation leaves out (they do not change that feature set)
ONLINE_SKIP = {"soft": ("refine",)}


# --- simulators ---------------------------------------------------------------------------------


def supported_datasets() -> list[str]:
    """Registry names whose simulator eval-bc can roll out."""
    from pipeline.config import known_datasets, load_dataset

    out = []
    for name in known_datasets():
        try:
            entry = load_dataset(name)
        except ConfigError:
            continue
        if entry.kind == "builtin" and entry.settings.get("generator") in ROLLOUT_GENERATORS:
            out.append(name)
    return sorted(out)


def simulator_for(entry: DatasetEntry) -> str:
    """The simulator of a dataset entry; ConfigError naming the datasets that have one."""
    gen = entry.settings.get("generator") if entry.kind == "builtin" else None
    if gen not in ROLLOUT_GENERATORS:
        raise ConfigError(
            f"eval-bc: dataset {entry.name!r} ({entry.kind}) has no simulator to roll a policy out in; "
            f"datasets that support it: {', '.join(supported_datasets())}"
        )
    return ROLLOUT_GENERATORS[gen]


class RolloutEnv:
    """One simulator, reset to evaluation scene (seed, episode); observations as in the dataset."""

    def __init__(self, simulator: str, seed: int, max_steps: int):
        self.simulator, self.seed = simulator, seed
        if simulator == "mw_hammer":
            from pipeline.builtin.mw_hammer import HammerImageEnv

            self.env: Any = HammerImageEnv(seed=EVAL_SEED_BASE + seed, max_steps=max_steps)
        else:
            from pipeline.builtin.sim_pickupcup import PickupCupEnv

            self.env = PickupCupEnv(max_steps=max_steps)

    def reset(self, episode: int) -> dict[str, np.ndarray]:
        if self.simulator == "mw_hammer":
            from pipeline.builtin.mw_hammer import episode_rng

            obs = self.env.sim.reset(episode_rng(EVAL_SEED_BASE + self.seed, episode))
            self.env._t = 0
            return self.env._obs(obs)
        s = int(np.random.SeedSequence((EVAL_SEED_BASE + self.seed, episode)).generate_state(1)[0])
        obs, _ = self.env.reset(seed=s)
        return obs

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        obs, _, terminated, truncated, info = self.env.step(np.clip(action, -1, 1).astype(np.float32))
        return obs, bool(info.get("is_success", terminated)), bool(terminated or truncated)

    def close(self) -> None:
        self.env.close()


# --- policy -------------------------------------------------------------------------------------


@dataclass
class TrainSettings:
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4


class Policy(torch.nn.Module):
    """g_phi: standardised input -> MLP -> action (the action scale is learned as is: [-1, 1])."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, action_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        layers: list[torch.nn.Module] = []
        width = len(mean)
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        layers.append(torch.nn.Linear(width, action_dim))
        self.net = torch.nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)

    @torch.no_grad()
    def act(self, x: np.ndarray) -> np.ndarray:
        return self(torch.as_tensor(x, dtype=torch.float32)[None])[0].numpy()


def train_policy(x: np.ndarray, y: np.ndarray, seed: int, settings: TrainSettings) -> tuple[Policy, float]:
    """Fit g_phi on (x, y) with squared error; returns the policy and its final training loss."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    std = x.std(axis=0)
    policy = Policy(x.mean(axis=0), np.where(std > 1e-6, std, 1.0), y.shape[1], settings.hidden)
    opt = torch.optim.AdamW(policy.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    loss = torch.zeros(())
    # One thread for this tiny MLP: intra-op threads spin-wait between its small kernels, which on a
    # busy machine made a 2000-step fit take minutes instead of seconds. Restored afterwards.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(settings.steps):
            idx = torch.from_numpy(rng.integers(0, len(x), size=min(settings.batch_size, len(x))))
            loss = torch.nn.functional.mse_loss(policy(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    policy.eval()
    return policy, float(loss.detach())


# --- evaluation ---------------------------------------------------------------------------------


@dataclass
class SeedResult:
    feature_set: str
    demos: int
    seed: int
    successes: int
    episodes: int
    mean_steps: float
    train_loss: float
    seconds_per_step: float

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


@dataclass
class BCReport:
    dataset: str
    store: Path
    demos: int
    episodes: int
    seeds: int
    max_steps: int
    with_state: bool
    results: list[SeedResult] = field(default_factory=list)
    seconds: float = 0.0
    seconds_pipeline: float = 0.0

    def summary(self, feature_set: str, demos: int) -> tuple[float, float]:
        """(mean success rate over seeds, standard error) in percent."""
        rs = [r for r in self.results if r.feature_set == feature_set and r.demos == demos]
        rates = np.array([r.rate for r in rs])
        if rates.size == 0:
            return float("nan"), float("nan")
        if rates.size > 1:
            se = rates.std(ddof=1) / math.sqrt(rates.size)
        else:
            p = rates[0]
            se = math.sqrt(p * (1 - p) / rs[0].episodes)
        return 100 * float(rates.mean()), 100 * float(se)

    def feature_sets(self) -> list[str]:
        return list(dict.fromkeys(r.feature_set for r in self.results))

    def demo_counts(self) -> list[int]:
        return sorted({r.demos for r in self.results})

    def table(self) -> str:
        col = f"{self.dataset}, {self.demos} demos (%)"
        rows = [("feature set", col, "s/step")]
        for fs in self.feature_sets():
            m, se = self.summary(fs, self.demos)
            sps = np.mean([r.seconds_per_step for r in self.results if r.feature_set == fs])
            rows.append((fs, f"{m:.1f} ± {se:.1f}", f"{sps:.2f}"))
        lines = [
            f"Behaviour cloning success, {self.episodes} episodes x {self.seeds} seed(s), "
            f"max {self.max_steps} steps, input: feature{' + state' if self.with_state else ''}",
            *aligned(rows),
        ]
        if len(self.demo_counts()) > 1:
            for fs in self.feature_sets():
                pts = ", ".join(f"{n}: {self.summary(fs, n)[0]:.1f}" for n in self.demo_counts())
                lines.append(f"{fs} success vs demos: {pts}")
        se_note = "std over seeds / sqrt(seeds)" if self.seeds > 1 else "binomial, one seed"
        lines.append(f"± = standard error ({se_note})")
        lines.append(f"wall time: pipeline {self.seconds_pipeline:.1f} s, total {self.seconds:.1f} s")
        return "\n".join(lines)


def _dataset_xy(fs: Any, feature_set: str, episodes: Sequence[int], with_state: bool):
    eps = {e.index: e for e in fs.episodes(feature_set, state=with_state)}
    x, y = [], []
    for i in episodes:
        e = eps[i]
        feats = e.features.astype(np.float32).reshape(len(e.features), -1)
        x.append(np.concatenate([feats, e.state.astype(np.float32)], 1) if with_state else feats)
        y.append(e.action.astype(np.float32))
    return np.concatenate(x), np.concatenate(y)


def rollout_episode(
    policy: Policy, online: Any, env: RolloutEnv, episode: int, with_state: bool
) -> tuple[bool, int, float]:
    """One episode; (success, steps, seconds per step incl. render, online features and policy)."""
    obs = env.reset(episode)
    t, done, ok = 0, False, False
    t0 = time.perf_counter()
    while not done:
        state = np.asarray(obs["observation.state"], np.float32)
        v = online.vector(obs["observation.image"], state, episode_index=episode, frame_index=t)
        v = v.astype(np.float32).reshape(-1)
        obs, ok, done = env.step(policy.act(np.concatenate([v, state]) if with_state else v))
        t += 1
        done = done or ok
    return ok, t, (time.perf_counter() - t0) / max(1, t)


def eval_bc(
    dataset: str,
    *,
    store: Path | None = None,
    demos: int = 10,
    episodes: int = 50,
    seeds: int = 3,
    feature_sets: Sequence[str] = DEFAULT_SETS,
    curve: Sequence[int] = (),
    max_steps: int | None = None,
    with_state: bool = False,
    train: TrainSettings | None = None,
    overrides: Sequence[str] = (),
    out_dir: Path | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> BCReport:
    """Train and roll out BC policies per feature set and seed; print, save CSV and plot."""
    from pipeline.config import build_config
    from pipeline.loader import FeatureStore
    from pipeline.online import OnlineFeatures
    from pipeline.registry import all_stages

    t0 = time.perf_counter()
    config = build_config(dataset, list(all_stages()), list(overrides))
    simulator = simulator_for(config.dataset)  # before any work: a dataset without a simulator fails here
    if demos < 1 or episodes < 1 or seeds < 1:
        raise ConfigError("eval-bc: --demos, --episodes and --seeds must be >= 1")
    store = up_to_date_store(config, store, progress=progress, echo=echo)
    t_pipe = time.perf_counter() - t0
    fs = FeatureStore(store)
    for name in feature_sets:
        fs.array_name(name)  # LoaderError listing what is present
    counts = sorted({demos, *curve})
    if counts[-1] > len(fs.episode_ids):
        raise ConfigError(
            f"eval-bc: {counts[-1]} demos asked for but store {store} has {len(fs.episode_ids)} episodes; "
            f"generate more (--set episodes=N) or lower --demos/--curve"
        )
    lengths = fs.episode_to - fs.episode_from
    env_cap = 200 if simulator == "mw_hammer" else 150
    steps_cap = max_steps or min(env_cap, math.ceil(1.5 * int(lengths.max())))
    report = BCReport(dataset, store, demos, episodes, seeds, steps_cap, with_state, seconds_pipeline=t_pipe)
    online = {n: OnlineFeatures(store, n, skip=ONLINE_SKIP.get(n, ())) for n in feature_sets}
    train = train or TrainSettings()
    out_dir = out_dir or EVAL_DIR / dataset
    out_dir.mkdir(parents=True, exist_ok=True)
    log = (out_dir / "bc_episodes.csv").open("w", newline="")
    log_w = csv.writer(log)
    log_w.writerow(["feature_set", "demos", "seed", "episode", "success", "steps", "seconds_per_step"])
    try:
        for seed in range(seeds):
            order = np.random.default_rng(seed).permutation(fs.episode_ids)
            env = RolloutEnv(simulator, seed, steps_cap)
            try:
                for n in counts:
                    chosen = [int(e) for e in order[:n]]
                    policies = {}
                    for name in feature_sets:
                        x, y = _dataset_xy(fs, name, chosen, with_state)
                        policies[name] = train_policy(x, y, seed, train)
                        echo(
                            f"{name} demos={n} seed={seed}: trained on {len(x)} frames of episodes {chosen} "
                            f"(loss {policies[name][1]:.4f})"
                        )
                    # episodes outermost: a run cut short still has every feature set on the same scenes
                    per: dict[str, list[tuple[bool, int, float]]] = {name: [] for name in feature_sets}
                    for e in range(episodes):
                        for name in feature_sets:
                            r = rollout_episode(policies[name][0], online[name], env, e, with_state)
                            per[name].append(r)
                            log_w.writerow([name, n, seed, e, int(r[0]), r[1], f"{r[2]:.3f}"])
                            log.flush()
                            echo(
                                f"  {name} demos={n} seed={seed} episode {e + 1}/{episodes}: "
                                f"{'success' if r[0] else 'fail'} after {r[1]} steps ({r[2]:.2f} s/step)"
                            )
                    for name in feature_sets:
                        rs = per[name]
                        report.results.append(
                            SeedResult(
                                name,
                                n,
                                seed,
                                sum(r[0] for r in rs),
                                episodes,
                                float(np.mean([r[1] for r in rs])),
                                policies[name][1],
                                float(np.sum([r[1] * r[2] for r in rs]) / max(1, sum(r[1] for r in rs))),
                            )
                        )
            finally:
                env.close()
    finally:
        log.close()
    report.seconds = time.perf_counter() - t0
    csv_path, png_path = write_outputs(report, out_dir)
    echo(report.table())
    echo(f"wrote {csv_path} and {png_path}")
    return report


def write_outputs(report: BCReport, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out_dir / "bc.csv", out_dir / "bc.png"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                *("dataset", "feature_set", "demos", "seed", "successes", "episodes", "success_rate"),
                *("mean_steps", "train_loss", "seconds_per_step", "max_steps", "with_state"),
            ]
        )
        for r in report.results:
            w.writerow(
                [
                    *(
                        report.dataset,
                        r.feature_set,
                        r.demos,
                        r.seed,
                        r.successes,
                        r.episodes,
                        f"{r.rate:.4f}",
                    ),
                    *(f"{r.mean_steps:.1f}", f"{r.train_loss:.5f}", f"{r.seconds_per_step:.3f}"),
                    *(report.max_steps, report.with_state),
                ]
            )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    counts = report.demo_counts()
    for fs in report.feature_sets():
        pts = [report.summary(fs, n) for n in counts]
        ax.errorbar(counts, [p[0] for p in pts], yerr=[p[1] for p in pts], marker="o", capsize=3, label=fs)
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("success rate (%)")
    ax.set_xticks(counts)
    ax.set_ylim(-2, 102)
    ax.set_title(f"{report.dataset}: BC success ({report.episodes} episodes x {report.seeds} seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path
