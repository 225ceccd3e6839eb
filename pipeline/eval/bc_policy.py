"""The behaviour-cloning policy and its training, as in R3M's evaluation.

An MLP ``a = g(x)`` with BatchNorm on its input (R3M: the embedding and the
proprioception are batch-normalised before the MLP), two hidden layers of 256,
trained with squared error by Adam (lr 1e-3, batch 32, 20k steps). BatchNorm's
running statistics and its epsilon bound how much a near-constant input
dimension (a slot that is almost always present, a fixed nail) is amplified at
rollout: at most 1/sqrt(1e-5) = 316x, where a standardisation with a 1e-6 std
floor allowed 10^6x (docs/eval.md). Checkpoints are kept at
evenly spaced steps, so an evaluation can screen them (R3M evaluates every
1000 steps and reports the best).

`AttentionPoolPolicy` puts a learned attention pooling over frozen patch tokens in
front of the same BatchNorm + MLP (the `flat_attn` baseline), trained with it.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@dataclass(frozen=True)
class TrainSettings:
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 20_000
    batch_size: int = 32
    lr: float = 1e-3
    # kept at steps/c, 2 steps/c, ..., steps. Two, as the shift suites use: on mw_hammer screening chose
    # the earlier one in 1 of 29 rows, and a third costs 3 more screening episodes a row (docs/eval.md)
    checkpoints: int = 2

    def checkpoint_steps(self) -> list[int]:
        n = max(1, min(self.checkpoints, self.steps))
        return sorted({max(1, round(self.steps * (i + 1) / n)) for i in range(n)})


class Policy(torch.nn.Module):
    """g: BatchNorm(input) -> MLP -> action (actions are learned on their own scale, [-1, 1])."""

    def __init__(self, input_dim: int, action_dim: int, hidden: Sequence[int]):
        super().__init__()
        layers: list[torch.nn.Module] = [torch.nn.BatchNorm1d(input_dim)]
        width = input_dim
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        layers.append(torch.nn.Linear(width, action_dim))
        self.net = torch.nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    @torch.no_grad()
    def act(self, x: np.ndarray) -> np.ndarray:
        """Actions of a batch (B, D) of inputs, or of one input (D,)."""
        x = np.asarray(x, np.float32)
        out = self(torch.as_tensor(x.reshape(-1, x.shape[-1])))
        return out.numpy().reshape(*x.shape[:-1], -1)


POOL_QUERIES = 1  # learned query tokens (AFA trains one)
POOL_HEAD_WIDTH = 64  # per attention head, as in the ViT backbones (DINOv2-S/14: 384 = 6 x 64)


class AttentionPoolPolicy(Policy):
    """Attentive pooling of frozen patch tokens (Tsagkas et al. 2025, Attentive Feature Aggregation;
    attentive probing): learned queries attend over the N patch tokens with multi-head attention, and
    the pooled tokens plus the rest of the input (the state) go through the same BatchNorm + MLP as
    every other row, trained end to end with it, so the policy learns where in the image to look.

    Input rows: the N x D tokens flattened, then the rest. With learned queries (not computed from the
    tokens) the key and value projections can act after the sum over tokens: a logit q.(W_k x + b_k)
    is (W_k^T q).x plus a constant, and W_v is linear. `pool` computes `attn`'s output, with its
    weights, that way: about 10x cheaper per training step on CPU (docs/eval.md); the tests check it
    against `nn.MultiheadAttention`'s forward.
    """

    def __init__(self, input_dim: int, action_dim: int, hidden: Sequence[int], *, tokens: int, dim: int):
        rest = input_dim - tokens * dim
        if rest < 0:
            raise ValueError(f"attention pooling: {input_dim} inputs cannot hold {tokens} tokens of {dim}")
        super().__init__(POOL_QUERIES * dim + rest, action_dim, hidden)
        self.tokens, self.dim = tokens, dim
        heads = dim // POOL_HEAD_WIDTH if dim % POOL_HEAD_WIDTH == 0 else 1
        self.attn = torch.nn.MultiheadAttention(dim, heads, batch_first=True)
        self.query = torch.nn.Parameter(0.02 * torch.randn(1, POOL_QUERIES, dim))  # ~uniform weights at first

    def pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens -> (B, Q, D): `attn(query, tokens, tokens)`, projections moved past the sum."""
        h, d = self.attn.num_heads, self.dim
        w_q, w_k, w_v = self.attn.in_proj_weight.view(3, h, d // h, d).unbind(0)
        b_q, _, b_v = self.attn.in_proj_bias.view(3, h, d // h).unbind(0)  # b_k: the same for every token
        q = (torch.einsum("qd,hed->qhe", self.query[0], w_q) + b_q) / math.sqrt(d // h)
        logits = torch.einsum("qhd,bnd->bqhn", torch.einsum("qhe,hed->qhd", q, w_k), tokens)
        mixed = torch.einsum("bqhn,bnd->bqhd", logits.softmax(-1), tokens)
        return self.attn.out_proj(torch.einsum("bqhd,hed->bqhe", mixed, w_v).add(b_v).flatten(2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.tokens * self.dim
        pooled = self.pool(x[:, :n].reshape(len(x), self.tokens, self.dim))
        return self.net(torch.cat([pooled.flatten(1), x[:, n:]], 1))


@runtime_checkable
class InputRows(Protocol):
    """Training inputs too large to hold as one array (bc_tokens.TokenInputs): a minibatch at a time."""

    @property
    def width(self) -> int: ...

    def __len__(self) -> int: ...

    def take(self, idx: np.ndarray) -> np.ndarray: ...


@dataclass
class Checkpoint:
    step: int
    policy: Policy
    loss: float  # mean training loss over the last 100 steps before it


def train_policy(
    x: np.ndarray | InputRows,
    y: np.ndarray,
    seed: int,
    settings: TrainSettings,
    model: Callable[[int, int, Sequence[int]], Policy] = Policy,
) -> list[Checkpoint]:
    """Fit g on (x, y) with squared error; the checkpoints in step order (eval mode). `model` builds
    g from (input width, action width, hidden), e.g. an `AttentionPoolPolicy` bound to its tokens.
    `x` is an array, or `InputRows` that give each minibatch (the same draws, so the same fit)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if isinstance(x, InputRows):
        width, rows = x.width, x
        batch_of = lambda idx: torch.from_numpy(rows.take(idx.numpy()))  # noqa: E731
    else:
        xt = torch.from_numpy(np.asarray(x, np.float32))
        width, batch_of = xt.shape[1], xt.__getitem__
    y = np.asarray(y, np.float32)
    if len(x) < 2:
        raise ValueError(f"train_policy: {len(x)} training frames; BatchNorm needs at least 2")
    if len(x) != len(y):
        raise ValueError(f"train_policy: {len(x)} input rows but {len(y)} actions")
    policy = model(width, y.shape[1], settings.hidden)
    opt = torch.optim.Adam(policy.parameters(), lr=settings.lr)
    yt = torch.from_numpy(y)
    keep = set(settings.checkpoint_steps())
    out: list[Checkpoint] = []
    recent: list[float] = []
    batch = max(2, min(settings.batch_size, len(x)))
    # One thread for this small MLP: intra-op threads spin-wait between its small kernels, which on a
    # busy machine made a fit take minutes instead of seconds. Restored afterwards.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy.train()
        for step in range(1, settings.steps + 1):
            idx = torch.from_numpy(rng.integers(0, len(x), size=batch))
            loss = torch.nn.functional.mse_loss(policy(batch_of(idx)), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            recent = [*recent[-99:], float(loss.detach())]
            if step in keep:
                snap = copy.deepcopy(policy).eval()
                out.append(Checkpoint(step, snap, float(np.mean(recent))))
    finally:
        torch.set_num_threads(threads)
    return out
