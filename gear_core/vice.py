"""VICE's reward: a success classifier D(s, g) (Fu et al. 2018, as the reset-free
baseline of MEDAL / Sharma et al. 2022 uses it).

Positives are goal examples (states in the success region of the commanded goal,
drawn once from the env's sampler); negatives are the states the policy visited while
commanded that goal. Each round the classifier trains ``epochs`` passes over the
negatives, every minibatch half positives and half negatives, and the policy's
reward for reaching s' is log D(s', g) (at most 0, higher nearer the goal examples).
One network conditioned on the goal serves both the forward and the backward goal."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from gear_core.config import ClassifierConfig
from gear_core.networks import GoalConditionedScalar, as_tensor

MIN_LOG_D = -10.0  # the reward's floor: log D of a state the classifier is sure is no goal


class SuccessClassifier(GoalConditionedScalar):
    """D(s, g) as its logit (``forward``)."""

    def __init__(self, state_low, state_high, config: ClassifierConfig, seed: int,
                 periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        super().__init__(state_low, state_high, config.network, seed, periodic_dims, goal_dims)

    def log_success(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """log D(s, g) for a batch (goals broadcast against states), floored at MIN_LOG_D."""
        logit = self.scores(states, goals)
        return nn.functional.logsigmoid(logit).clamp(min=MIN_LOG_D).numpy().astype(np.float64)


def train_classifier(model: SuccessClassifier, optimizer: torch.optim.Optimizer, positives: np.ndarray,
                     positive_goals: np.ndarray, negatives: np.ndarray, negative_goals: np.ndarray,
                     config: ClassifierConfig, rng: np.random.Generator) -> dict[str, float]:
    """``config.epochs`` passes over the negatives in balanced minibatches (binary
    cross-entropy). Returns the last epoch's loss and the classifier's accuracy on the
    positives and on the negatives afterwards."""
    if len(positives) == 0 or len(negatives) == 0:
        raise ValueError(f"the success classifier needs positives and negatives, got {len(positives)} and {len(negatives)}")
    pos_s, pos_g = as_tensor(positives), as_tensor(positive_goals)
    neg_s, neg_g = as_tensor(negatives), as_tensor(negative_goals)
    half = max(1, config.batch_size // 2)
    batches = max(1, -(-len(negatives) // half))
    labels = torch.cat([torch.ones(half), torch.zeros(half)])
    losses: list[float] = []
    model.train()
    for _ in range(config.epochs):
        order = torch.as_tensor(rng.permutation(len(negatives)))
        epoch = []
        for b in range(batches):
            neg = order[b * half:(b + 1) * half]
            if len(neg) < half:  # the last, short batch: topped up at random
                neg = torch.cat([neg, torch.as_tensor(rng.integers(0, len(negatives), size=half - len(neg)))])
            pos = torch.as_tensor(rng.integers(0, len(positives), size=half))
            logits = model(torch.cat([pos_s[pos], neg_s[neg]]), torch.cat([pos_g[pos], neg_g[neg]]))
            loss = nn.functional.binary_cross_entropy_with_logits(logits, labels)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            epoch.append(loss.item())
        losses.append(float(np.mean(epoch)))
    model.eval()
    with torch.no_grad():
        pos_acc = float((model(pos_s, pos_g) > 0).float().mean())
        neg_acc = float((model(neg_s, neg_g) <= 0).float().mean())
    return {"classifier_loss": losses[-1], "classifier_positive_accuracy": pos_acc,
            "classifier_negative_accuracy": neg_acc, "classifier_negatives": float(len(negatives))}
