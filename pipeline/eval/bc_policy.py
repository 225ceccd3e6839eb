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
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class TrainSettings:
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 20_000
    batch_size: int = 32
    lr: float = 1e-3
    checkpoints: int = 3  # kept at steps/c, 2 steps/c, ..., steps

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


@dataclass
class Checkpoint:
    step: int
    policy: Policy
    loss: float  # mean training loss over the last 100 steps before it


def train_policy(x: np.ndarray, y: np.ndarray, seed: int, settings: TrainSettings) -> list[Checkpoint]:
    """Fit g on (x, y) with squared error; the checkpoints in step order (eval mode)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    if len(x) < 2:
        raise ValueError(f"train_policy: {len(x)} training frames; BatchNorm needs at least 2")
    policy = Policy(x.shape[1], y.shape[1], settings.hidden)
    opt = torch.optim.Adam(policy.parameters(), lr=settings.lr)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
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
            loss = torch.nn.functional.mse_loss(policy(xt[idx]), yt[idx])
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
