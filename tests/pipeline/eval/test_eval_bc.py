"""eval-bc: R3M-style training with checkpoints, lockstep rollouts in MuJoCo, calibration, outputs."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch
import zarr
from fixtures_data import register_builtin

from pipeline.core.errors import ConfigError
from pipeline.eval.bc import PolicyFits, Protocol, TrainingData, eval_bc, simulator_for, supported_datasets
from pipeline.eval.bc_policy import TrainSettings, train_policy
from pipeline.eval.bc_rollout import BatchInputs, Job, RolloutEnv, Scene, run_lockstep
from pipeline.eval.bc_tokens import TokenTable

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


def test_train_screen_fresh_and_outputs(hammer_registry):
    tmp = hammer_registry
    lines: list[str] = []
    protocol = Protocol(
        demos=1,
        seeds=1,
        screen=2,
        fresh=3,
        horizon=3,
        envs=2,
        scene_offset=7,
        train=TrainSettings(steps=20, checkpoints=2),
    )
    report = eval_bc(
        "bc_hammer",
        store=tmp / "s.zarr",
        protocol=protocol,
        feature_sets=["soft_geom", "flat_cls"],
        overrides=SETS,
        out_dir=tmp / "out",
        progress=False,
        echo=lines.append,
    )
    assert report.feature_sets() == ["soft_geom", "flat_cls", "blind", "oracle"]
    for r in report.results:
        assert r.checkpoint_steps == [10, 20] and r.chosen_step in (10, 20)
        assert r.screen_episodes == 2 and len(r.screen_successes) == 2 and r.fresh_episodes == 3
        assert r.seconds_per_step > 0 and all(s <= 3 for s in r.success_steps)
    episodes = list(csv.DictReader((tmp / "out" / "bc_episodes.csv").open()))
    assert len(episodes) == 4 * (2 * 2 + 3)  # sets x (checkpoints x screen + fresh)
    soft = [e for e in episodes if e["feature_set"] == "soft_geom"]
    screen = {(e["checkpoint_step"], e["scene"]) for e in soft if e["phase"] == "screen"}
    assert screen == {(c, s) for c in ("10", "20") for s in ("0", "1")}  # every checkpoint, same scenes
    fresh = [e for e in soft if e["phase"] == "fresh"]
    assert {e["scene_base"] for e in fresh} == {"2007"} and {e["scene_base"] for e in soft} == {
        "1007",
        "2007",
    }
    assert all(int(e["steps"]) <= 3 for e in episodes)
    summary = list(csv.DictReader((tmp / "out" / "bc.csv").open()))
    assert {s["feature_set"] for s in summary} == {"soft_geom", "flat_cls", "blind", "oracle"}
    assert (tmp / "out" / "bc.png").stat().st_size > 1000
    text = "\n".join(lines)
    assert "calibration:" in text and "95% CI" in text and "wall time" in text
    assert "WARNING: the oracle-state policy" in text  # 3 steps cannot drive a nail

    with pytest.raises(ConfigError, match="has 1 episodes"):
        eval_bc("bc_hammer", store=tmp / "s.zarr", protocol=Protocol(demos=2), overrides=SETS, progress=False)


def one_input(featurize) -> BatchInputs:
    """Inputs for jobs that all read one input: featurize(images, states, objects) -> (B, D)."""

    def inputs(rows, images, states, objects):
        return {n: (featurize(images[r], states[r], objects[r]), 0.0) for n, r in rows.items()}

    return inputs


def _demo_xy(root):
    from pipeline.sources import make_source

    src = make_source("lerobot", {"root": str(root)})
    raw = src.read(0, src.scan().n_frames)
    objects = zarr.open_group(str(root / "soft_ground_truth.zarr"), mode="r")["object_state"][...]
    return np.concatenate([raw["state"], objects], 1), raw["action"]


def test_oracle_policy_drives_the_nail(hammer_ds):
    """The harness works: a policy on the true object state succeeds on its demonstrations' scenes."""
    x, y = _demo_xy(hammer_ds)
    policy = train_policy(x, y, seed=0, settings=TrainSettings(steps=3000, checkpoints=1))[-1].policy
    envs = [RolloutEnv("mw_hammer", horizon=200) for _ in range(2)]
    try:
        jobs = [Job("oracle", policy, Scene(0, i)) for i in range(2)]  # dataset seed 0: attempts 0, 1
        out = run_lockstep(
            envs, jobs, one_input(lambda images, s, o: np.concatenate([s, o], 1)), lambda o: None
        )
    finally:
        for env in envs:
            env.close()
    assert [o.success for o in out] == [True, True], [(o.success, o.steps) for o in out]
    assert all(o.steps < 200 for o in out)


def test_lockstep_gives_the_episodes_one_environment_gives(hammer_ds):
    x, y = _demo_xy(hammer_ds)
    policy = train_policy(x[:, :4], y, seed=0, settings=TrainSettings(steps=300, checkpoints=1))[-1].policy
    jobs = [Job(i, policy, Scene(7, i)) for i in range(3)]

    def run(n_envs: int):
        envs = [RolloutEnv("mw_hammer", horizon=25) for _ in range(n_envs)]
        try:
            out = run_lockstep(envs, jobs, one_input(lambda images, s, o: s), lambda o: None)
        finally:
            for env in envs:
                env.close()
        return sorted((o.job.key, o.success, o.steps) for o in out)

    assert run(1) == run(2)


def test_lockstep_mixes_inputs_in_one_batch_and_runs_the_jobs_a_finished_episode_queues():
    """Jobs of two inputs share every batch, each policy gets its own input's rows, and jobs that
    `on_done` returns run in rank order on the freed environments."""

    class Policy:
        def __init__(self, width: int):
            self.width, self.seen = width, 0

        def act(self, x: np.ndarray) -> np.ndarray:
            assert x.shape[1] == self.width
            self.seen += len(x)
            return np.zeros((len(x), 4), np.float32)

    batches: list[dict[str, int]] = []

    def inputs(rows, images, states, objects):
        batches.append({n: len(r) for n, r in rows.items()})
        return {
            n: (states[r] if n == "state" else np.concatenate([states[r], objects[r]], 1), 0.001)
            for n, r in rows.items()
        }

    envs = [RolloutEnv("mw_hammer", horizon=3) for _ in range(2)]
    width = envs[0].reset(Scene(7, 0))["observation.state"].shape[0]
    small, wide = Policy(width), Policy(width + envs[0].object_state().shape[0])
    jobs = [
        Job(("first", 0), small, Scene(7, 0), "state", rank=1),
        Job(("first", 1), wide, Scene(7, 1), "both", 1),
    ]
    queued = [
        Job(("later", 2), small, Scene(7, 2), "state", 2),
        Job(("sooner", 3), wide, Scene(7, 3), "both", 0),
    ]

    def done(o):
        return queued if o.job.key == ("first", 1) else None

    try:
        out = run_lockstep(envs, jobs, inputs, done)
    finally:
        for env in envs:
            env.close()
    assert [o.job.key[0] for o in out] == ["first", "first", "sooner", "later"]
    assert all(o.steps == 3 and o.seconds > 0 for o in out)
    assert batches[0] == {"state": 1, "both": 1} and len(batches) == 6  # 3 steps of 2 jobs, twice
    assert small.seen == wide.seen == 6


def test_unsupported_dataset_names_the_supported_ones(hammer_registry):
    with pytest.raises(ConfigError, match="datasets that support it: .*mw_hammer.*sim_pickupcup"):
        eval_bc("shapestacks_sim", progress=False)
    assert "bc_hammer" in supported_datasets()


def test_simulator_for_lerobot_entry_refused(registry):
    from pipeline.engine.config import load_dataset

    with pytest.raises(ConfigError, match="no simulator"):
        simulator_for(load_dataset("tiny"))


def test_policy_fits_a_mapping_and_keeps_checkpoints():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(256, 12)).astype(np.float32) * 5 + 3  # BatchNorm standardises inside
    w = rng.normal(size=(12, 4)).astype(np.float32)
    y = np.tanh(((x - 3) / 5) @ w / 3)
    ckpts = train_policy(x, y, seed=0, settings=TrainSettings(steps=900, checkpoints=3))
    assert [c.step for c in ckpts] == [300, 600, 900]
    assert ckpts[-1].loss < 0.1 * float(np.var(y)) and ckpts[-1].loss < ckpts[0].loss
    assert ckpts[-1].policy.act(x[0]).shape == (4,) and ckpts[-1].policy.act(x[:5]).shape == (5, 4)


def test_near_constant_input_does_not_blow_up_the_policy():
    """A dimension that barely varies in training (a slot that is always present) stays harmless."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 3)).astype(np.float32)
    x[:, 2] = 1.0 + rng.normal(scale=1e-7, size=200)
    y = np.tanh(x[:, :2])
    policy = train_policy(x, y, seed=0, settings=TrainSettings(steps=500, checkpoints=1))[-1].policy
    moved = x[:10].copy()
    moved[:, 2] = 0.99  # a change 10^5 x its training std
    assert np.abs(policy.act(moved) - policy.act(x[:10])).max() < 50


def test_command_line_protocol():
    from pipeline.cli import parser
    from pipeline.cli.eval import bc_protocol

    default = bc_protocol(parser().parse_args(["eval-bc"]))
    assert default == Protocol()
    assert default.with_state and default.train.steps == 20_000 and default.train.batch_size == 32
    quick = bc_protocol(parser().parse_args(["eval-bc", "--quick", "--fresh", "5", "--no-state"]))
    assert quick.seeds == 1 and quick.fresh == 5 and quick.train.steps == Protocol.quick().train.steps
    assert not quick.with_state and not quick.screened and quick.screen_episodes_per_row == 0
    steps = bc_protocol(parser().parse_args(["eval-bc", "--train-steps", "300", "--checkpoints", "3"]))
    assert steps.train.checkpoint_steps() == [100, 200, 300]
    assert bc_protocol(parser().parse_args(["eval-bc", "--scene-offset", "100"])).scene_offset == 100
    split = bc_protocol(parser().parse_args(["eval-bc", "--first-seed", "2", "--seeds", "1"]))
    assert list(split.seed_range) == [2]
    assert bc_protocol(parser().parse_args(["eval-bc", "--train-workers", "1"])).train_workers == 1


def test_protocol_refuses_what_cannot_run():
    with pytest.raises(ConfigError, match="train-steps and --checkpoints"):
        Protocol(train=TrainSettings(steps=0)).check()
    with pytest.raises(ConfigError, match="horizon must be in 1..500"):
        Protocol(horizon=501).check()
    with pytest.raises(ConfigError, match="must be >= 1"):
        Protocol(fresh=0).check()
    with pytest.raises(ConfigError, match="train workers must be >= 1"):
        Protocol(train_workers=0).check()
    Protocol(scene_offset=997).check()  # 3 seeds: screening bases up to 1999, fresh from 2997
    with pytest.raises(ConfigError, match="scene-offset must be in 0..997"):
        Protocol(scene_offset=998).check()
    with pytest.raises(ConfigError, match=r"scene-offset must be in 0..995 with seeds 2..4"):
        Protocol(first_seed=2, scene_offset=997).check()
    with pytest.raises(ConfigError, match="first-seed must be >= 0"):
        Protocol(first_seed=-1).check()


def test_shifted_rollouts_pair_with_the_fresh_scenes(hammer_registry):
    """--shift: the chosen checkpoint also runs the same fresh scenes under each shift; the report
    has a column per shift and pooled, and bc_shifts.csv one row per set, seed and shift. The set is
    soft_compact, whose projection is fitted on the training demos and runs in front of the policy."""
    tmp = hammer_registry
    lines: list[str] = []
    protocol = Protocol(
        demos=1,
        seeds=1,
        screen=1,
        fresh=2,
        horizon=2,
        envs=2,
        train=TrainSettings(steps=10, checkpoints=1),
        shifts=("distractors", "camera"),
    )
    report = eval_bc(
        "bc_hammer",
        store=tmp / "s.zarr",
        protocol=protocol,
        feature_sets=["soft_compact", "flat_cls"],
        calibration=False,
        overrides=SETS,
        out_dir=tmp / "out_shift",
        progress=False,
        echo=lines.append,
    )
    for r in report.results:
        assert r.train_loss > 0
        assert sorted(r.shift_outcomes) == ["camera", "distractors"]
        assert all(len(v) == 2 for v in r.shift_outcomes.values()) and len(r.fresh_outcomes) == 2
    episodes = list(csv.DictReader((tmp / "out_shift" / "bc_episodes.csv").open()))
    fresh = [
        (e["feature_set"], e["shift"], e["scene_base"], e["scene"]) for e in episodes if e["phase"] == "fresh"
    ]
    for fs in ("soft_compact", "flat_cls"):
        scenes = {
            shift: {(b, s) for f, sh, b, s in fresh if f == fs and sh == shift}
            for shift in ("", "camera", "distractors")
        }
        assert scenes[""] == scenes["camera"] == scenes["distractors"] and len(scenes[""]) == 2
    rows = list(csv.DictReader((tmp / "out_shift" / "bc_shifts.csv").open()))
    assert len(rows) == 2 * 3 and {r["shift"] for r in rows} == {"none", "camera", "distractors"}
    text = "\n".join(lines)
    assert "Under visual shifts" in text and "pooled" in text and "McNemar" in text
    assert report.rate("soft_compact", "pooled")[3] == 4


def test_mcnemar_exact_on_a_hand_case():
    from pipeline.eval.intervals import mcnemar_exact

    a = [True, True, True, True, True, False, True]
    b = [False, False, False, False, False, False, True]
    only_a, only_b, p = mcnemar_exact(a, b)
    assert (only_a, only_b) == (5, 0)
    assert p == pytest.approx(2 * 0.5**5)  # two-sided: 1/16
    with pytest.raises(ValueError, match="not paired"):
        mcnemar_exact(a, b[:-1])


def test_command_line_shift_protocol():
    from pipeline.cli import parser
    from pipeline.cli.eval import bc_protocol

    p = bc_protocol(
        parser().parse_args(["eval-bc", "--shift", "lighting,texture", "--shift-strength", "0.5"])
    )
    assert p.shifts == ("lighting", "texture") and p.shift_strength == 0.5
    with pytest.raises(ConfigError, match="unknown shift"):
        bc_protocol(parser().parse_args(["eval-bc", "--shift", "fog"])).check()


# one fitting process: the resume tests patch fit_policies, which a spawned worker would not see
TINY_SUITE = Protocol(
    demos=1,
    seeds=1,
    screen=1,
    fresh=2,
    horizon=2,
    envs=2,
    train_workers=1,
    train=TrainSettings(steps=10, checkpoints=1),
)


def test_policies_fitted_side_by_side_are_the_ones_fitted_here(tmp_path):
    """Two worker processes give each policy the weights this process gives it, in the order asked;
    a token set's workers read the tokens from the file this process wrote (bc_tokens)."""
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(60, 3, 4)).astype(np.float16)
    table = TokenTable.write(tmp_path / "t.npy", 60, lambda a, b: tokens[a:b], lambda n: None)
    data = TrainingData(
        action=rng.uniform(-1, 1, (60, 4)).astype(np.float32),
        state=rng.normal(size=(60, 5)).astype(np.float32),
        objects=rng.normal(size=(60, 3)).astype(np.float32),
        features={"flat_cls": rng.normal(size=(60, 8)).astype(np.float32), "flat_attn": table},
        shapes={"flat_cls": (8,), "flat_attn": (3, 4)},
    ).select(np.arange(50, 10, -1))  # a seed's demos, in its order
    protocol = Protocol(train=TrainSettings(steps=60, checkpoints=2, hidden=(16,)))
    names = ["oracle", "flat_cls", "flat_attn", "blind"]
    here = dict(PolicyFits(1).fit(names, data, 3, protocol, 0))
    fits = PolicyFits(2)
    try:
        apart = list(fits.fit(names, data, 3, protocol, 0))
        assert fits.pool is not None  # it did run in the workers
    finally:
        fits.close()
    assert [n for n, _ in apart] == names
    for name, ckpts in apart:
        assert [c.step for c in ckpts] == [c.step for c in here[name]] == [30, 60]
        for a, b in zip(ckpts, here[name], strict=True):
            assert a.loss == b.loss, name
            for (k, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
                assert torch.equal(x, y), (name, k)


def _record_rows(monkeypatch, calls: list[str], stop_at: list[str]) -> None:
    """Record in `calls` each row eval-bc computes (trains); the first fresh episode of a row named in
    `stop_at` raises KeyboardInterrupt (a Ctrl-C while it runs, the rows before it saved)."""
    import pipeline.eval.bc as bc

    real_fit, real_done = bc.fit_policies, bc.SeedRun.done

    def fit(name, *a, **kw):
        calls.append(name)
        return real_fit(name, *a, **kw)

    def done(self, o):
        if o.job.inputs in stop_at and o.job.key[0] == "fresh":
            raise KeyboardInterrupt
        return real_done(self, o)

    monkeypatch.setattr(bc, "fit_policies", fit)
    monkeypatch.setattr(bc.SeedRun, "done", done)


def _suite(tmp, out, protocol: Protocol = TINY_SUITE, overrides: tuple[str, ...] = ()):
    """soft_geom and flat_cls on the module's store, no calibration rows."""
    return eval_bc(
        "bc_hammer",
        store=tmp / "s.zarr",
        protocol=protocol,
        feature_sets=["soft_geom", "flat_cls"],
        calibration=False,
        overrides=[*SETS, *overrides],
        out_dir=out,
        progress=False,
        echo=lambda s: None,
    )


def test_one_checkpoint_goes_straight_to_the_fresh_scenes(hammer_registry):
    """With one checkpoint there is nothing to choose (--quick): no screening episode runs, and the
    table says so instead of a best-of-checkpoints rate."""
    tmp = hammer_registry
    lines: list[str] = []
    out = tmp / "out_one_ckpt"
    report = eval_bc(
        "bc_hammer",
        store=tmp / "s.zarr",
        protocol=TINY_SUITE,
        feature_sets=["flat_cls"],
        overrides=SETS,
        out_dir=out,
        progress=False,
        echo=lines.append,
    )
    episodes = list(csv.DictReader((out / "bc_episodes.csv").open()))
    assert {e["phase"] for e in episodes} == {"fresh"} and len(episodes) == 3 * TINY_SUITE.fresh
    assert all(r.screen_episodes == 0 and r.screen_successes == [] for r in report.results)
    table = report.table()
    assert table in "\n".join(lines) and "one checkpoint (nothing to screen) on 2 fresh scenes" in table
    row = next(line for line in table.splitlines() if line.startswith("flat_cls")).split()
    assert row[5] == "-"  # best-of-ckpt %: after the name, the rate, the interval (2) and the seed


# The child of the kill -9 test: `soft eval-bc`, with save_row wrapped so that the run says so on
# stdout after its first finished row is on disk and then waits; the test kills it on that line (an
# event, not a deadline), so the kill always lands after one row and before the next.
KILLABLE_EVAL = """
import sys, time
import pipeline.eval.bc as bc
saved = bc.save_row

def save_then_wait(out_dir, key, result):
    saved(out_dir, key, result)
    print("saved", result.feature_set, flush=True)
    time.sleep(600)

bc.save_row = save_then_wait
from pipeline.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_suite_killed_with_sigkill_keeps_its_finished_row(hammer_registry, monkeypatch):
    """kill -9 of `soft eval-bc` right after its first row is saved: no handler runs, the row file is
    whole, and the re-run reuses it and computes only the other row."""
    import os
    import signal
    import subprocess
    import sys

    import pipeline.eval.bc as bc

    tmp = hammer_registry
    out = tmp / "out_sigkill"
    p, t = TINY_SUITE, TINY_SUITE.train
    args = ["eval-bc", "--dataset", "bc_hammer", "--store", str(tmp / "s.zarr"), "--out", str(out)]
    args += ["--feature-sets", "soft_geom,flat_cls", "--no-calibration", "--no-progress"]
    for flag, value in [
        ("--demos", p.demos),
        ("--seeds", p.seeds),
        ("--screen", p.screen),
        ("--fresh", p.fresh),
        ("--horizon", p.horizon),
        ("--envs", p.envs),
        ("--train-workers", p.train_workers),
        ("--train-steps", t.steps),
        ("--checkpoints", t.checkpoints),
    ]:
        args += [flag, str(value)]
    for s_ in SETS:
        args += ["--set", s_]
    errors = tmp / "sigkill_child.err"  # a file, not a pipe: a pipe nobody reads can fill and block
    with errors.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", KILLABLE_EVAL, *args],
            env=dict(os.environ),
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
        line = ""
        for line in proc.stdout:  # until the first row is saved (or the run ends without one)
            if line.startswith("saved"):
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert line.startswith("saved"), errors.read_text()[-2000:]
    assert proc.returncode == -signal.SIGKILL
    killed_in = line.split()[1]
    saved = list((out / "rows").glob("*.json"))
    assert len(saved) == 1 and not list((out / "rows").glob("*.tmp"))
    first = bc.load_row(out, saved[0].stem)
    assert first is not None and first.feature_set == killed_in

    calls: list[str] = []
    _record_rows(monkeypatch, calls, [])
    report = _suite(tmp, out)
    assert calls == [n for n in ("soft_geom", "flat_cls") if n != killed_in] and report.rows_reused == 1
    assert report.of(killed_in)[0] == first


def test_a_killed_suite_resumes_without_recomputing_finished_rows(hammer_registry, monkeypatch):
    """The run stops (Ctrl-C) during its second row; the re-run reuses the first row from disk,
    computes only the others, and a changed protocol computes everything again."""
    import pipeline.eval.bc as bc

    tmp = hammer_registry
    out = tmp / "out_resume"
    calls: list[str] = []
    stop_at = ["flat_cls"]
    _record_rows(monkeypatch, calls, stop_at)
    with pytest.raises(KeyboardInterrupt):
        _suite(tmp, out)
    assert calls == ["soft_geom", "flat_cls"] and len(list((out / "rows").glob("*.json"))) == 1
    first = bc.load_row(out, next(iter(sorted((out / "rows").glob("*.json")))).stem)

    calls.clear()
    stop_at.clear()
    report = _suite(tmp, out)
    assert calls == ["flat_cls"] and report.rows_reused == 1
    assert report.of("soft_geom")[0] == first
    episodes = list(csv.DictReader((out / "bc_episodes.csv").open()))
    assert {e["feature_set"] for e in episodes} == {"soft_geom", "flat_cls"}  # the reused row's kept

    calls.clear()
    _suite(tmp, out, dataclasses.replace(TINY_SUITE, fresh=3))
    assert calls == ["soft_geom", "flat_cls"]


def test_a_suite_split_over_runs_by_first_seed_joins_in_one_report(hammer_registry, monkeypatch):
    """--first-seed runs a later seed alone; a run over all seeds then computes only the others and
    reports every seed, the split-off rows unchanged."""
    tmp = hammer_registry
    out = tmp / "out_split"
    calls: list[str] = []
    _record_rows(monkeypatch, calls, [])
    later = _suite(tmp, out, dataclasses.replace(TINY_SUITE, first_seed=1))
    assert calls == ["soft_geom", "flat_cls"] and {r.seed for r in later.results} == {1}

    calls.clear()
    both = _suite(tmp, out, dataclasses.replace(TINY_SUITE, seeds=2))
    assert calls == ["soft_geom", "flat_cls"] and both.rows_reused == 2  # seed 0 computed, seed 1 reused
    assert {r.seed for r in both.results} == {0, 1}
    assert [r for r in both.results if r.seed == 1] == later.results


def test_rows_resume_after_a_run_that_rebuilt_a_stage_and_outlive_stages_they_do_not_read(
    hammer_registry, monkeypatch
):
    """A suite whose first run rebuilt a stage (its run record says "recomputed", the next one's
    "fresh") still resumes; a row is keyed by the stages its input is computed from, so a bind
    change recomputes soft_geom's row and keeps flat_cls's."""
    tmp = hammer_registry
    out = tmp / "out_rebuilt"
    calls: list[str] = []
    stop_at = ["flat_cls"]

    def run(weight: float):
        return _suite(tmp, out, overrides=(f"bind.colour_weight={weight}",))

    _record_rows(monkeypatch, calls, stop_at)
    with pytest.raises(KeyboardInterrupt):
        run(0.3)
    # this run (re)built bind: "new" or "recomputed" in its record, "fresh" in the next run's
    assert zarr.open_group(tmp / "s.zarr", mode="r").attrs["stages"]["bind"]["status"] != "fresh"

    calls.clear()
    stop_at.clear()
    report = run(0.3)
    assert calls == ["flat_cls"] and report.rows_reused == 1

    calls.clear()
    report = run(0.35)
    assert calls == ["soft_geom"] and report.rows_reused == 1
    assert len(list((out / "rows").glob("*.json"))) == 3  # soft_geom at both weights, flat_cls once
