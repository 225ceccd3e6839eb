"""eval-bc on a one-episode mw_hammer store: training, online rollouts in MuJoCo, outputs, bad input."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from fixtures_data import register_builtin

from pipeline.config import ConfigError
from pipeline.eval_bc import TrainSettings, eval_bc, simulator_for, supported_datasets, train_policy

pytestmark = pytest.mark.integration

SETS = ["ingest.size=112", "run.chunk_frames=16"]


@pytest.fixture(scope="module")
def hammer_registry(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bc")
    register_builtin(tmp / "reg", "bc_hammer", "mw_hammer", tmp / "ds", episodes=1, seed=0)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
        mp.setenv("MUJOCO_GL", "egl")
        yield tmp


def test_train_rollout_and_outputs(hammer_registry):
    tmp = hammer_registry
    lines: list[str] = []
    report = eval_bc(
        "bc_hammer",
        store=tmp / "s.zarr",
        demos=1,
        episodes=2,
        seeds=1,
        max_steps=3,
        train=TrainSettings(steps=20),
        overrides=SETS,
        out_dir=tmp / "out",
        progress=False,
        echo=lines.append,
    )
    assert [r.feature_set for r in report.results] == ["soft", "flat_cls", "flat_pool"]
    for r in report.results:
        assert r.episodes == 2 and r.demos == 1 and 0 <= r.successes <= 2
        assert r.mean_steps <= 3 and r.seconds_per_step > 0
    episodes = list(csv.DictReader((tmp / "out" / "bc_episodes.csv").open()))
    assert len(episodes) == 6  # 2 episodes x 3 feature sets, episodes outermost
    assert [e["feature_set"] for e in episodes[:3]] == ["soft", "flat_cls", "flat_pool"]
    summary = list(csv.DictReader((tmp / "out" / "bc.csv").open()))
    assert {s["feature_set"] for s in summary} == {"soft", "flat_cls", "flat_pool"}
    assert (tmp / "out" / "bc.png").stat().st_size > 1000
    text = "\n".join(lines)
    assert "Behaviour cloning success" in text and "wall time" in text

    with pytest.raises(ConfigError, match="has 1 episodes"):
        eval_bc(
            "bc_hammer", store=tmp / "s.zarr", demos=2, episodes=1, seeds=1, overrides=SETS, progress=False
        )


def test_unsupported_dataset_names_the_supported_ones(hammer_registry):
    with pytest.raises(ConfigError, match="datasets that support it: .*mw_hammer.*sim_pickupcup"):
        eval_bc("shapestacks_sim", progress=False)
    assert "bc_hammer" in supported_datasets()


def test_simulator_for_lerobot_entry_refused(registry):
    from pipeline.config import load_dataset

    with pytest.raises(ConfigError, match="no simulator"):
        simulator_for(load_dataset("tiny"))


def test_policy_fits_a_mapping():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(256, 12)).astype(np.float32) * 5 + 3  # standardised inside the policy
    w = rng.normal(size=(12, 4)).astype(np.float32)
    y = np.tanh(((x - 3) / 5) @ w / 3)
    policy, loss = train_policy(x, y, seed=0, settings=TrainSettings(steps=600))
    assert loss < 0.1 * float(np.var(y))
    assert policy.act(x[0]).shape == (4,)
