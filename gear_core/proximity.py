"""The proximity model d_phi(s, g) learned from binary comparisons (Bradley-Terry).

A label says which of s_i, s_j is closer to g. With distances d_i = d_phi(s_i, g) and
d_j = d_phi(s_j, g), the Bradley-Terry model puts

    P(s_i closer than s_j) = exp(-d_i) / (exp(-d_i) + exp(-d_j)) = sigmoid(d_j - d_i)

and training minimises the cross-entropy of the labels under it. "I don't know"
answers carry no label and never reach this module.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from gear_core.config import ProximityConfig
from gear_core.networks import GoalConditionedScalar, as_tensor


class ProximityModel(GoalConditionedScalar):
    def __init__(self, state_low, state_high, config: ProximityConfig, seed: int,
                 periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        super().__init__(state_low, state_high, config.network, seed, periodic_dims, goal_dims)

    def distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """d_phi for a batch (goals broadcast against states)."""
        return self.scores(states, goals).numpy().astype(np.float64)


def bradley_terry_prob(d_i: torch.Tensor, d_j: torch.Tensor) -> torch.Tensor:
    """P(s_i is closer to the goal than s_j) given their distances."""
    return torch.sigmoid(d_j - d_i)


def bradley_terry_loss(d_i: torch.Tensor, d_j: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy; y = 1 when s_i is closer, 0 when s_j is."""
    return nn.functional.binary_cross_entropy_with_logits(d_j - d_i, y)


def split_holdout(n: int, holdout: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    perm = rng.permutation(n)
    k = int(round(n * holdout)) if n >= 5 else 0
    return perm[k:], perm[:k]


def train_proximity(model: ProximityModel, optimizer: torch.optim.Optimizer, s_i: np.ndarray, s_j: np.ndarray,
                    goals: np.ndarray, y: np.ndarray, config: ProximityConfig,
                    rng: np.random.Generator) -> dict[str, float]:
    """Trains on (1 - holdout) of the labels; reports loss and held-out accuracy
    (NaN when there are too few labels to hold any out)."""
    n = len(y)
    if n == 0:
        return {"proximity_loss": float("nan"), "proximity_heldout_accuracy": float("nan"), "proximity_labels": 0}
    train_idx, test_idx = split_holdout(n, config.holdout, rng)
    si, sj, g, yt = as_tensor(s_i), as_tensor(s_j), as_tensor(goals), as_tensor(y)
    losses = []
    model.train()
    for _ in range(config.steps):
        b = torch.as_tensor(rng.choice(train_idx, size=min(config.batch_size, len(train_idx)), replace=len(train_idx) < config.batch_size))
        loss = bradley_terry_loss(model(si[b], g[b]), model(sj[b], g[b]), yt[b])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        losses.append(loss.item())
    model.eval()
    acc = float("nan")
    if len(test_idx):
        with torch.no_grad():
            t = torch.as_tensor(test_idx)
            p = bradley_terry_prob(model(si[t], g[t]), model(sj[t], g[t]))
            acc = float(((p > 0.5).float() == yt[t]).float().mean())
    k = max(1, len(losses) // 10)
    return {"proximity_loss": float(np.mean(losses[-k:])), "proximity_heldout_accuracy": acc,
            "proximity_labels": int(n)}
