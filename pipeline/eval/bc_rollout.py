"""Rolling BC policies out in the simulators of the built-in datasets, several environments in lockstep.

A scene is (base, index): mw_hammer draws the hammer with ``rng((base, index))``,
sim_pickupcup resets with ``SeedSequence((base, index))``. The datasets were
generated with base 0 (their seed), so evaluation bases never repeat a
demonstration's scene:

- ``SCREEN_BASE + seed``: scenes shared by every checkpoint and feature set of a seed;
- ``FRESH_BASE + seed``: scenes only the chosen checkpoint sees, for the unbiased rate;
- ``TUNE_BASE``: scenes for developing the harness; never used by eval-bc.

`run_lockstep` steps N environments together: each step renders N frames,
computes their features in one batch (the backbone is the cost, and a batch
is 1.5-3x cheaper per frame than single frames on CPU) and asks each job's
policy for its action. An environment whose episode ends takes the next job,
of any feature set, so eval-bc runs every feature set of a seed together.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.engine.config import ConfigError, DatasetEntry

SCREEN_BASE, FRESH_BASE, TUNE_BASE = 1000, 2000, 5000
# generator of a built-in dataset -> the simulator its demonstrations came from
ROLLOUT_GENERATORS = {
    "mw_hammer": "mw_hammer",
    "mw_hammer_mcap": "mw_hammer",
    "sim_pickupcup": "sim_pickupcup",
}


def supported_datasets() -> list[str]:
    """Registry names whose simulator eval-bc can roll out."""
    from pipeline.engine.config import known_datasets, load_dataset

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


SHIFT_SEED = 7000  # shift draws: rng((SHIFT_SEED, base, index, shift)), apart from every scene base


@dataclass(frozen=True)
class Scene:
    """A scene (base, index), optionally seen under a visual shift (pipeline/builtin/shifts.py):
    the same physics, objects and start state as the unshifted scene, another picture."""

    base: int
    index: int
    shift: str | None = None


class RolloutEnv:
    """One simulator with the dataset's observations; `reset(scene)` draws that scene."""

    def __init__(self, simulator: str, horizon: int, shift_strength: float = 1.0):
        self.simulator, self.horizon, self.shift_strength = simulator, horizon, shift_strength
        self._shifter: Any = None
        self._expert: Any = None
        if simulator == "mw_hammer":
            from pipeline.builtin.mw_hammer import HammerImageEnv

            self.env: Any = HammerImageEnv(max_steps=horizon)
        elif simulator == "sim_pickupcup":
            from pipeline.builtin.sim_pickupcup import PickupCupEnv

            self.env = PickupCupEnv(max_steps=horizon)
        else:
            raise ConfigError(
                f"no simulator {simulator!r}; known: {', '.join(set(ROLLOUT_GENERATORS.values()))}"
            )

    def reset(self, scene: Scene) -> dict[str, np.ndarray]:
        shifter = self.shifter()
        shifter.apply(None)
        if self.simulator == "mw_hammer":
            from pipeline.builtin.mw_hammer import episode_rng

            raw = self.env.sim.reset(episode_rng(scene.base, scene.index))
            self.env._t, self.env._raw = 0, raw
        else:
            s = int(np.random.SeedSequence((scene.base, scene.index)).generate_state(1)[0])
            self.env.reset(seed=s)
        if scene.shift is not None:
            shifter.apply(self.shift_draw(scene, scene.shift))
        return self.env._obs(self.env._raw) if self.simulator == "mw_hammer" else self.env._obs()

    def shift_draw(self, scene: Scene, shift: str) -> Any:
        """The scene's draw of `shift`, as at its reset: seeded by the scene, placed against the
        task objects where they are now (call right after `reset`)."""
        from pipeline.builtin.shifts import SHIFTS

        rng = np.random.default_rng((SHIFT_SEED, scene.base, scene.index, SHIFTS.index(shift)))
        return self.shifter().draw(shift, rng, self._data(), self.task_xy(), self.shift_strength)

    def observe_with_mask(self) -> tuple[np.ndarray, np.ndarray]:
        """The current picture (under the active shift) and its ground-truth object ids."""
        if self.simulator == "mw_hammer":
            rgb, mask = self.env.sim.observe(with_mask=True)
            assert mask is not None
            return rgb, mask
        return self.env.render_with_mask()

    def expert_action(self) -> np.ndarray:
        """The dataset's scripted expert at the current state (the demonstrations' policy)."""
        if self.simulator == "mw_hammer":
            if self._expert is None:
                from metaworld.policies import SawyerHammerV3Policy

                self._expert = SawyerHammerV3Policy()
            return np.asarray(self._expert.get_action(self.env._raw), np.float32)
        return np.asarray(self.env.expert_action(), np.float32)

    def shifter(self) -> Any:
        if self._shifter is None:
            from pipeline.builtin.shifts import Shifter

            holder = self.env.sim if self.simulator == "mw_hammer" else self.env
            self._shifter = Shifter(self._data_model(), holder.renderer, holder)
        return self._shifter

    def _data_model(self) -> Any:
        return self.env.sim.env.model if self.simulator == "mw_hammer" else self.env.model

    def _data(self) -> Any:
        return self.env.sim.env.data if self.simulator == "mw_hammer" else self.env.data

    def task_xy(self) -> np.ndarray:
        """(n, 2) table-plane positions distractors keep away from: the task objects and the hand."""
        d = self._data()
        if self.simulator == "mw_hammer":
            bodies = ("hammer", "box", "hand")
        else:
            bodies = ("target_cup", "distractor_cup", "hand")
        return np.stack([d.body(b).xpos[:2] for b in bodies])

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        """(observation, success, episode over)."""
        obs, _, terminated, truncated, info = self.env.step(np.clip(action, -1, 1).astype(np.float32))
        ok = bool(info.get("is_success", terminated))
        return obs, ok, bool(ok or terminated or truncated)

    def object_state(self) -> np.ndarray:
        return self.env.object_state()

    def close(self) -> None:
        self.env.close()


# Policy inputs of a mixed batch: ({input name: rows of the batch}, images (B,H,W,3) u8, states (B,S),
# object states (B,O)) -> {input name: ((len(rows), D) inputs, seconds of that input's own work)}
BatchInputs = Callable[
    [Mapping[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray], dict[str, tuple[np.ndarray, float]]
]


@dataclass(frozen=True)
class Job:
    key: Any  # the caller's label, e.g. (checkpoint, phase)
    policy: Any  # has act((B, D)) -> (B, A)
    scene: Scene
    inputs: str = ""  # which input the policy reads (a feature set)
    rank: int = 0  # queued jobs start lowest rank first, then in the order they were queued


@dataclass(frozen=True)
class Outcome:
    job: Job
    success: bool
    steps: int
    seconds: float  # wall time of the episode's steps: its environment's, and its share of each batch


def run_lockstep(
    envs: Sequence[RolloutEnv],
    jobs: Iterable[Job],
    featurize: BatchInputs,
    on_done: Callable[[Outcome], Iterable[Job] | None],
) -> list[Outcome]:
    """Every job's episode, `len(envs)` at a time; outcomes in completion order.

    `on_done` may return more jobs (a policy whose screening finished has its fresh scenes to run):
    they join the queue, so no environment idles while any job waits, whichever input it reads. A
    batch's inputs come from one `featurize` call for all its jobs, so feature sets that share work
    (the backbone) share it over the whole batch. An episode's seconds are its environment's steps
    plus, per batch, the seconds of its input's own work split over that input's rows and the rest
    (the policies, what `featurize` shares) split over every row.
    """
    queue: list[tuple[int, int, Job]] = []
    order = itertools.count()

    def push(new: Iterable[Job] | None) -> None:
        for job in new or ():
            heapq.heappush(queue, (job.rank, next(order), job))

    active: dict[int, tuple[Job, dict[str, np.ndarray], int, float]] = {}
    outcomes: list[Outcome] = []
    push(jobs)

    def fill() -> None:
        for i in range(len(envs)):
            if i not in active and queue:
                job = heapq.heappop(queue)[2]
                active[i] = (job, envs[i].reset(job.scene), 0, 0.0)

    fill()
    while active:
        t0 = time.perf_counter()
        idx = sorted(active)
        images = np.stack([active[i][1]["observation.image"] for i in idx])
        states = np.stack([np.asarray(active[i][1]["observation.state"], np.float32) for i in idx])
        objects = np.stack([envs[i].object_state() for i in idx])
        by_input: dict[str, list[int]] = {}
        for j, i in enumerate(idx):
            by_input.setdefault(active[i][0].inputs, []).append(j)
        rows = {n: np.asarray(r) for n, r in by_input.items()}
        inputs = featurize(rows, images, states, objects)
        actions: np.ndarray | None = None
        own = np.zeros(len(idx))
        for n, r in rows.items():
            x, seconds = inputs[n]
            x = np.asarray(x, np.float32)
            own[r] = seconds / len(r)
            by_policy: dict[int, list[int]] = {}
            for k, j in enumerate(r):
                by_policy.setdefault(id(active[idx[j]][0].policy), []).append(k)
            for ks in by_policy.values():
                a = active[idx[r[ks[0]]]][0].policy.act(x[ks])
                if actions is None:
                    actions = np.zeros((len(idx), a.shape[1]), np.float32)
                actions[r[ks]] = a
        assert actions is not None
        share = own + (time.perf_counter() - t0 - own.sum()) / len(idx)
        for j, i in enumerate(idx):
            job, _, t, secs = active[i]
            t1 = time.perf_counter()
            obs, ok, over = envs[i].step(actions[j])
            t, secs = t + 1, secs + share[j] + time.perf_counter() - t1
            if over:
                outcome = Outcome(job, ok, t, secs)
                outcomes.append(outcome)
                del active[i]
                push(on_done(outcome))
            else:
                active[i] = (job, obs, t, secs)
        fill()
    return outcomes
