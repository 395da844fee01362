"""Behaviour cloning: pre-train a Q-network's weights on expert (observation, action) pairs.

The Q-network's outputs divided by ``temperature`` are the logits of a softmax policy, trained
with cross-entropy on the expert's discrete action. The temperature keeps the cloned Q-values'
spread near the scale of the environment's returns (about 1), so that DQN's temporal-difference
updates afterwards refine the ranking the expert taught instead of first wiping out logits that
are an order of magnitude too large.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from vp3d.errors import InputError

__all__ = ["BCParams", "behaviour_clone", "bc_loss"]


@dataclass(frozen=True)
class BCParams:
    """``epochs`` over the demonstrations in mini-batches of ``batch_size``, Adam with
    ``learning_rate``; ``temperature`` as in the module docstring."""

    epochs: int = 4
    batch_size: int = 64
    learning_rate: float = 3e-4
    temperature: float = 0.05

    def __post_init__(self) -> None:
        if not isinstance(self.epochs, int) or self.epochs < 0:
            raise InputError(f"must be a non-negative integer, got {self.epochs!r}",
                             field="BCParams.epochs")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise InputError(f"must be a positive integer, got {self.batch_size!r}",
                             field="BCParams.batch_size")
        if not self.learning_rate > 0 or not self.temperature > 0:
            raise InputError("learning_rate and temperature must be positive",
                             field="BCParams")


def _batches(n: int, size: int, rng: np.random.Generator):
    order = rng.permutation(n)
    for i in range(0, n, size):
        yield order[i:i + size]


def bc_loss(q_net: nn.Module, obs: NDArray[np.uint8], actions: NDArray[np.int64],
            temperature: float = BCParams.temperature, batch_size: int = 256) -> float:
    """Mean cross-entropy of ``q_net``'s softmax policy on (obs, actions), without gradients."""
    total, n = 0.0, len(actions)
    with torch.no_grad():
        for i in range(0, n, batch_size):
            logits = q_net(torch.as_tensor(obs[i:i + batch_size]).float()) / temperature
            target = torch.as_tensor(actions[i:i + batch_size])
            total += float(nn.functional.cross_entropy(logits, target, reduction="sum"))
    return total / max(n, 1)


def behaviour_clone(q_net: nn.Module, obs: NDArray[np.uint8], actions: NDArray[np.int64],
                    params: BCParams = BCParams(), *, seed: int = 0) -> list[float]:
    """Train ``q_net`` (uint8 image batches (B, C, H, W) -> (B, n_actions); it normalises
    them itself, as SB3's networks do) in place; returns the mean training loss per epoch.
    Mini-batches are shuffled by a generator seeded from ``seed``."""
    if len(obs) != len(actions) or len(actions) == 0:
        raise InputError(f"need as many observations as actions (> 0), got {len(obs)} and "
                         f"{len(actions)}", field="demos")
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    optimizer = torch.optim.Adam(q_net.parameters(), lr=params.learning_rate)
    q_net.train()
    history: list[float] = []
    for _ in range(params.epochs):
        losses = []
        for idx in _batches(len(actions), params.batch_size, rng):
            logits = q_net(torch.as_tensor(obs[idx]).float()) / params.temperature
            loss = nn.functional.cross_entropy(logits, torch.as_tensor(actions[idx]))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
        history.append(float(np.mean(losses)))
    q_net.eval()
    return history
