"""flat_attn's training tokens: written to disk once, mapped by every fitting process, gathered per batch."""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

import pipeline.eval.bc_tokens as bc_tokens
from pipeline.eval.bc_policy import AttentionPoolPolicy, TrainSettings, train_policy
from pipeline.eval.bc_tokens import TokenInputs, TokenTable, dir_name, dir_owner, token_dir


def tokens(n: int = 50, t: int = 4, d: int = 8, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 3, (n, t, d)).astype(np.float16)


@pytest.fixture
def table(tmp_path, monkeypatch) -> tuple[TokenTable, np.ndarray]:
    monkeypatch.setattr(bc_tokens, "WRITE_FRAMES", 16)  # 50 frames: four blocks, the last one short
    x = tokens()
    reads, done = [], []

    def read(a: int, b: int) -> np.ndarray:
        reads.append((a, b))
        return x[a:b]

    t = TokenTable.write(tmp_path / "t.npy", len(x), read, done.append)
    assert reads == [(0, 16), (16, 32), (32, 48), (48, 50)] and sum(done) == 50
    return t, x


def test_written_blocks_read_back_exactly_as_float32(table):
    t, x = table
    assert len(t) == 50 and t.frame_shape == (4, 8) and t.width == 32
    assert t.tokens().dtype == np.float16  # the store's dtype on disk: half the bytes of float32
    idx = np.array([7, 0, 49, 7])  # any order, repeats: a minibatch's draw
    got = t.take(idx)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, x[idx].reshape(4, -1).astype(np.float32))


def test_a_selection_is_a_row_index_and_composes(table):
    t, x = table
    rows = np.array([40, 3, 3, 12, 0])
    s = t.select(rows)
    assert len(s) == 5 and s.path == t.path
    np.testing.assert_array_equal(s.take(np.arange(5)), x[rows].reshape(5, -1).astype(np.float32))
    ss = s.select(np.array([4, 0]))
    np.testing.assert_array_equal(ss.take(np.arange(2)), x[[0, 40]].reshape(2, -1).astype(np.float32))
    with pytest.raises(IndexError, match="t.npy"):
        TokenTable(t.path, np.array([50]))


def test_a_pickled_table_carries_its_path_not_its_tokens(table):
    t, x = table
    t.take(np.arange(3))  # mapped here; the map does not travel
    blob = pickle.dumps(t.select(np.arange(50)))
    assert len(blob) < x.nbytes / 2
    back = pickle.loads(blob)
    np.testing.assert_array_equal(back.take(np.arange(50)), t.take(np.arange(50)))


def test_inputs_are_the_tokens_then_the_state(table):
    t, x = table
    state = np.arange(100, dtype=np.float32).reshape(50, 2)
    rows = TokenInputs(t, state)
    assert len(rows) == 50 and rows.width == 34
    got = rows.take(np.array([5, 1]))
    np.testing.assert_array_equal(got[:, :32], x[[5, 1]].reshape(2, -1).astype(np.float32))
    np.testing.assert_array_equal(got[:, 32:], state[[5, 1]])
    assert TokenInputs(t, None).width == 32
    with pytest.raises(ValueError, match="50 token rows but 3 state rows"):
        TokenInputs(t, state[:3])


def test_a_policy_fitted_from_the_file_is_the_one_fitted_from_the_array(table):
    """The same draws read from disk: every weight and every loss equal to the in-memory fit."""
    t, x = table
    state = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    y = np.random.default_rng(2).uniform(-1, 1, (50, 2)).astype(np.float32)
    array = np.concatenate([x.reshape(50, -1).astype(np.float32), state], 1)
    model = lambda i, a, h: AttentionPoolPolicy(i, a, h, tokens=4, dim=8)  # noqa: E731
    settings = TrainSettings(steps=40, checkpoints=2, hidden=(16,), batch_size=8)
    here = train_policy(array, y, seed=5, settings=settings, model=model)
    disk = train_policy(TokenInputs(t, state), y, seed=5, settings=settings, model=model)
    for a, b in zip(here, disk, strict=True):
        assert a.step == b.step and a.loss == b.loss
        for (k, p), q in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
            assert torch.equal(p, q), k
    with pytest.raises(ValueError, match="50 input rows but 49 actions"):
        train_policy(TokenInputs(t, state), y[:49], seed=5, settings=settings, model=model)


def test_the_token_dir_is_removed_and_a_dead_runs_dir_too(tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    host = socket.gethostname()
    stale = tmp_path / dir_name(host, int(dead.stdout))
    stale.mkdir()
    (stale / "flat_attn.npy").write_bytes(b"x")
    live = tmp_path / dir_name(host, os.getppid())  # a running process's: left alone
    live.mkdir()
    with token_dir(tmp_path) as d:
        assert d is not None and d.is_dir() and d.name == dir_name(host, os.getpid())
        assert not stale.exists() and live.exists()
        (d / "flat_attn.npy").write_bytes(b"x")
    assert not d.exists()
    with pytest.raises(RuntimeError), token_dir(tmp_path) as d:
        raise RuntimeError("a failed fit")
    assert not d.exists()
    with token_dir(tmp_path / "none", wanted=False) as d:
        assert d is None
    assert not (tmp_path / "none").exists()


def test_another_machines_token_dir_is_left_alone_even_with_this_pid(tmp_path):
    """Runs on two machines can share an output folder: a pid dead here, or this very pid, may be
    a live run there."""
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    other = f"not-{socket.gethostname()}"
    theirs = [tmp_path / dir_name(other, int(dead.stdout)), tmp_path / dir_name(other, os.getpid())]
    for d in theirs:
        d.mkdir()
        (d / "flat_attn.npy").write_bytes(b"theirs")
    with token_dir(tmp_path) as mine:
        assert mine not in theirs
        (mine / "flat_attn.npy").write_bytes(b"mine")
        assert all((d / "flat_attn.npy").read_bytes() == b"theirs" for d in theirs)
    assert all(d.exists() for d in theirs) and not mine.exists()


@pytest.mark.parametrize(
    ("name", "owner"),
    [
        (".tokens-lab-pc.example.org-123", ("lab-pc.example.org", 123)),
        (".tokens-123", None),  # a pid without its host: not a name this module makes
        (".tokens-host-", None),
        (".tokens-notes", None),
    ],
)
def test_a_token_dirs_owner_comes_from_its_name(name, owner):
    assert dir_owner(name) == owner
    if owner is not None:
        assert dir_name(*owner) == name
