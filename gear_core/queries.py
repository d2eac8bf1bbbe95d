"""Which comparisons to ask: the pairs of states a person is shown for one goal.

Sub-goal selection draws among the candidates the proximity model ranks closest to the
goal (softmax over -d_phi), so what the model must get right is the order at the top
of its ranking: a state it wrongly puts there is chosen, a wrong order far down never
matters. ``ranked_pairs`` therefore asks about the states the current model ranks
closest: half the pairs two of them (the order among them), half one of them against a
state drawn from the whole pool (a state wrongly ranked high is caught against the
rest). ``random_pairs`` is the uniform draw (the paper's, and the only one possible
before a model exists).
"""

from __future__ import annotations

import math

import numpy as np


def random_pairs(n_states: int, n_pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n_pairs`` index pairs (i, j), i != j, uniform over a pool of ``n_states``."""
    if n_states < 2:
        raise ValueError(f"a comparison needs two states, the pool has {n_states}")
    i = rng.integers(0, n_states, n_pairs)
    j = (i + rng.integers(1, n_states, n_pairs)) % n_states
    return i, j


def ranked_pairs(distances: np.ndarray, n_pairs: int, top_fraction: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i != j, over a pool whose model distances to the goal are
    ``distances``: i among the ``top_fraction`` of the pool the model ranks closest
    (at least 2 states); j among them too for the first half of the pairs, and from
    the whole pool for the rest."""
    d = np.asarray(distances, dtype=np.float64)
    n = len(d)
    if n < 2:
        raise ValueError(f"a comparison needs two states, the pool has {n}")
    if not 0.0 < top_fraction <= 1.0:
        raise ValueError(f"top_fraction must be in (0, 1], got {top_fraction!r}")
    top = np.sort(np.argsort(d, kind="stable")[:max(2, math.ceil(top_fraction * n))])
    k = len(top)
    at = rng.integers(0, k, n_pairs)  # i's place in the top set
    i = top[at]
    among = np.arange(n_pairs) < (n_pairs + 1) // 2
    j = np.where(among, top[(at + rng.integers(1, k, n_pairs)) % k],  # another of the top set
                 (i + rng.integers(1, n, n_pairs)) % n)  # another state of the pool
    return i, j
