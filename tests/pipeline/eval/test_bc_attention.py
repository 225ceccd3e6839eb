"""flat_attn: a learned attention query over the frozen patch tokens, trained with the BC policy."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch
from fixtures_data import register_builtin

from pipeline.eval.bc import Protocol, eval_bc, fit_policies, rollout_inputs, store_data
from pipeline.eval.bc_policy import AttentionPoolPolicy, TrainSettings, train_policy

SETS = ["ingest.size=112", "run.chunk_frames=16"]
# the flat sets read attend alone: the object stages are left out of the store, to keep the test short
OFF = [f"{s}.enabled=false" for s in ("background", "odin", "maskcut", "refine", "describe", "track", "bind")]


def test_pooling_is_multihead_attention_with_a_learned_query():
    """`pool`, with the projections moved past the sum over tokens, gives nn.MultiheadAttention's output."""
    torch.manual_seed(0)
    policy = AttentionPoolPolicy(5 * 128 + 3, 2, (16,), tokens=5, dim=128)
    assert policy.attn.num_heads == 2
    with torch.no_grad():  # away from the near-uniform start, and biases that are not zero
        policy.query.normal_()
        policy.attn.in_proj_bias.normal_()
        policy.attn.out_proj.bias.normal_()
    tokens = 3 * torch.randn(4, 5, 128)
    want, weights = policy.attn(policy.query.expand(4, -1, -1), tokens, tokens)
    assert weights.max() > 0.5  # the weights are far from uniform: the test sees the attention
    torch.testing.assert_close(policy.pool(tokens), want, rtol=1e-4, atol=1e-5)
    assert policy(torch.randn(6, 5 * 128 + 3)).shape == (6, 2)


def test_the_policy_learns_which_token_to_read():
    """The action is the content of whichever token carries a marker. A mean over the tokens holds it
    1:15 with the others' noise; the learned query finds the marked token."""
    rng = np.random.default_rng(0)
    n, tokens, dim = 512, 16, 8
    x = rng.normal(size=(n, tokens, dim)).astype(np.float32)
    x[..., 0] = 0.0
    where = rng.integers(0, tokens, n)
    x[np.arange(n), where, 0] = 3.0
    y = np.tanh(x[np.arange(n), where, 1:3])
    state = rng.normal(size=(n, 3)).astype(np.float32)  # passed through beside the pooled token
    inputs = np.concatenate([x.reshape(n, -1), state], 1)
    model = lambda i, a, h: AttentionPoolPolicy(i, a, h, tokens=tokens, dim=dim)  # noqa: E731
    ckpts = train_policy(inputs, y, seed=0, settings=TrainSettings(steps=400, checkpoints=2), model=model)
    policy = ckpts[-1].policy
    assert isinstance(policy, AttentionPoolPolicy)
    assert ckpts[-1].loss < ckpts[0].loss and ckpts[-1].loss < 0.25 * float(y.var())
    with torch.no_grad():
        t = torch.from_numpy(x)
        _, weights = policy.attn(policy.query.expand(n, -1, -1), t, t)  # (n, 1, tokens), heads averaged
    assert float(weights[np.arange(n), 0, where].mean()) > 0.5  # it looks at the marked token
    assert policy.act(inputs[:7]).shape == (7, 2)


@pytest.fixture(scope="module")
def attn_run(tmp_path_factory):
    """One tiny eval-bc run of flat_attn beside flat_cls, with a shift, on a one-demo mw_hammer."""
    tmp = tmp_path_factory.mktemp("bc_attn")
    register_builtin(tmp / "reg", "bc_attn_hammer", "mw_hammer", tmp / "ds", episodes=1, seed=0)
    protocol = Protocol(
        demos=1,
        seeds=1,
        screen=1,
        fresh=2,
        horizon=3,
        envs=2,
        train=TrainSettings(steps=20, checkpoints=2),
        shifts=("distractors",),
    )
    lines: list[str] = []

    def run():
        return eval_bc(
            "bc_attn_hammer",
            store=tmp / "s.zarr",
            protocol=protocol,
            feature_sets=["flat_attn", "flat_cls"],
            calibration=False,
            overrides=[*SETS, *OFF],
            out_dir=tmp / "out",
            progress=False,
            echo=lines.append,
        )

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFT_DATASETS", str(tmp / "reg"))
        report = run()
        yield tmp, report, "\n".join(lines), run


@pytest.mark.integration
def test_flat_attn_rolls_out_online_and_reports_its_row(attn_run):
    tmp, report, text, _ = attn_run
    assert report.feature_sets() == ["flat_attn", "flat_cls"]
    (row,) = report.of("flat_attn")
    assert row.checkpoint_steps == [10, 20] and row.train_loss > 0
    assert len(row.fresh_outcomes) == 2 and len(row.shift_outcomes["distractors"]) == 2
    episodes = [
        e for e in csv.DictReader((tmp / "out" / "bc_episodes.csv").open()) if e["feature_set"] == "flat_attn"
    ]
    # 2 checkpoints x 1 screening scene, 2 fresh scenes, and the same 2 under the shift
    assert len(episodes) == 2 + 2 + 2 and {e["shift"] for e in episodes} == {"", "distractors"}
    assert all(1 <= int(e["steps"]) <= 3 for e in episodes)
    assert any(line.split()[:1] == ["flat_attn"] for line in text.splitlines())  # its table row
    assert "flat_attn" in {r["feature_set"] for r in csv.DictReader((tmp / "out" / "bc.csv").open())}
    assert "Under visual shifts" in text


@pytest.mark.integration
def test_flat_attn_trains_on_the_stored_tokens_the_rollout_computes(attn_run):
    """The store keeps the patch tokens (retention all); a policy fitted on them lowers its loss,
    and the online features of a stored frame are its stored tokens."""
    from pipeline.consumers.loader import FeatureStore

    tmp = attn_run[0]
    fs = FeatureStore(tmp / "s.zarr")
    (tmp / "tokens").mkdir(exist_ok=True)
    data = store_data(fs, None, ["flat_attn"], tmp / "tokens")  # the config is read for the oracle only
    tokens, dim = data.shapes["flat_attn"]
    assert not list((tmp / "out").glob(".tokens-*"))  # the run removed its copy of the tokens
    assert (tokens, dim) == (64, 384)  # 112 px / 14 = 8 x 8 patches of DINOv2-S/14
    protocol = Protocol(train=TrainSettings(steps=300, checkpoints=3))
    ckpts = fit_policies("flat_attn", data, seed=0, protocol=protocol, slots=0)
    assert all(isinstance(c.policy, AttentionPoolPolicy) for c in ckpts)
    assert ckpts[-1].loss < ckpts[0].loss

    online, stages = rollout_inputs(tmp / "s.zarr", ["flat_attn"], with_state=True, overrides=SETS[:1])
    assert stages["flat_attn"] == ("attend", "ingest")  # flat_attn's rows are keyed by these only
    images, states = np.asarray(fs.array("frames/image")[:4]), data.state[:4]
    x, _ = online({"flat_attn": np.arange(4)}, images, states, np.zeros((4, 0), np.float32))["flat_attn"]
    stored = data.inputs("flat_attn", with_state=True).take(np.arange(4))
    assert x.shape == stored.shape
    # 112 px: a different batch size moves some float16 values by a rounding step (docs/eval.md)
    np.testing.assert_allclose(x, stored, rtol=1e-2, atol=2e-2)
    assert ckpts[-1].policy.act(x).shape == (4, data.action.shape[1])


@pytest.mark.integration
def test_a_resumed_run_copies_no_tokens_for_finished_rows(attn_run, monkeypatch):
    """Every row finished: the re-run reuses them, and neither reads nor copies the patch tokens."""
    import pipeline.eval.bc as bc

    copied: list[str] = []
    real = bc.store_tokens
    monkeypatch.setattr(bc, "store_tokens", lambda fs, name, *a: copied.append(name) or real(fs, name, *a))
    report = attn_run[3]()
    assert report.rows_reused == 2 and copied == []
    # flat_attn's row removed: that run copies the tokens (and only for it), then removes them
    (row,) = [p for p in (attn_run[0] / "out" / bc.ROWS_DIR).glob("*.json") if '"flat_attn"' in p.read_text()]
    row.unlink()
    report = attn_run[3]()
    assert report.rows_reused == 1 and copied == ["attend/feats"] and row.is_file()
    assert not list((attn_run[0] / "out").glob(".tokens-*"))
