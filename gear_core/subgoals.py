"""Sub-goal selection: among candidate states, prefer those the proximity model
thinks closest to the goal, among those the density says are reachable."""

from __future__ import annotations

import numpy as np


def softmax_choice(scores: np.ndarray, temperature: float, rng: np.random.Generator) -> int:
    """Index drawn with probability softmax(scores / temperature)."""
    z = np.asarray(scores, dtype=np.float64) / temperature
    z = z - z.max()
    p = np.exp(z)
    p /= p.sum()
    return int(rng.choice(len(p), p=p))


def sample_subgoal(distances: np.ndarray, reachable: np.ndarray | None, temperature: float,
                   rng: np.random.Generator) -> int | None:
    """Index of the chosen candidate, drawn with probability softmax(-d / temperature)
    over the reachable candidates (all of them when ``reachable`` is None: HuGE).
    Returns None when no candidate is reachable: the caller explores at random."""
    d = np.asarray(distances, dtype=np.float64)
    if reachable is None:
        allowed = np.arange(len(d))
    else:
        allowed = np.flatnonzero(np.asarray(reachable, dtype=bool))
    if allowed.size == 0:
        return None
    return int(allowed[softmax_choice(-d[allowed], temperature, rng)])
