"""Hindsight relabelling (GCSL) as pure functions over arrays.

The buffer is a set of streams: runs of consecutive stored steps (a stream is what one
robot did without a break; reset-free, that is one collector's shard of one round). For step t1 of a stream
a relabelled goal is the state reached after a later-or-equal step t2 of the same
stream, at most ``window`` steps on: goal = next_state[t2], t1 <= t2 < t1 + window. The
action taken at t1 is then a good action for reaching that goal from states[t1].
"""

from __future__ import annotations

import numpy as np


def stream_ends(stream_ids: np.ndarray) -> np.ndarray:
    """For each row, the index of the last row of its stream (rows grouped by stream)."""
    stream_ids = np.asarray(stream_ids)
    n = len(stream_ids)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    change = np.flatnonzero(stream_ids[1:] != stream_ids[:-1])
    last = np.append(change, n - 1)
    starts = np.insert(change + 1, 0, 0)
    ends = np.empty(n, dtype=np.int64)
    for s, e in zip(starts, last):
        ends[s : e + 1] = e
    return ends


def episode_streams(stream_ids: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Stream ids split further at every episode boundary (a new commanded goal), for
    relabelling within one trajectory as GCSL defines it: rows grouped by stream, then
    by episode; each (stream, episode) run gets an id of its own (0, 1, 2, ...)."""
    stream_ids, episodes = np.asarray(stream_ids), np.asarray(episodes)
    if len(stream_ids) != len(episodes):
        raise ValueError(f"stream_ids ({len(stream_ids)}) and episodes ({len(episodes)}) differ in length")
    if len(stream_ids) == 0:
        return np.zeros(0, dtype=np.int64)
    change = (stream_ids[1:] != stream_ids[:-1]) | (episodes[1:] != episodes[:-1])
    return np.concatenate([[0], np.cumsum(change)]).astype(np.int64)


def hindsight_indices(ends: np.ndarray, window: int, batch: int, rng: np.random.Generator,
                      pool: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (t1, t2) with t1 <= t2 <= ends[t1] and t2 - t1 < window, t1 uniform over
    the rows (over ``pool``, row indices, when given)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    n = len(ends)
    if n == 0 or (pool is not None and len(pool) == 0):
        raise ValueError("cannot relabel an empty buffer")
    t1 = rng.integers(0, n, size=batch) if pool is None else np.asarray(pool)[rng.integers(0, len(pool), size=batch)]
    hi = np.minimum(t1 + window - 1, ends[t1])
    t2 = t1 + np.floor(rng.random(batch) * (hi - t1 + 1)).astype(np.int64)
    return t1, t2


def mixed_hindsight_indices(ends: np.ndarray, window: int, batch: int, rng: np.random.Generator,
                            demo_rows: np.ndarray, demo_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """``hindsight_indices`` where ``round(demo_fraction * batch)`` of the pairs start at
    one of ``demo_rows`` (none when there are no demo rows) and the rest anywhere."""
    n_demo = int(round(demo_fraction * batch)) if len(demo_rows) else 0
    t1, t2 = hindsight_indices(ends, window, batch - n_demo, rng)
    if not n_demo:
        return t1, t2
    d1, d2 = hindsight_indices(ends, window, n_demo, rng, pool=demo_rows)
    return np.concatenate([d1, t1]), np.concatenate([d2, t2])


def next_revisits(states: np.ndarray, stream_ids: np.ndarray, decimals: int = 6) -> np.ndarray:
    """For each row, the next row of the same stream that starts from the same state
    (equal to ``decimals`` places), or -1 when the stream never comes back to it."""
    states = np.asarray(states, dtype=np.float64)
    n = len(states)
    out = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return out
    key = np.round(states.reshape(n, -1), decimals) + 0.0  # -0.0 sorts as 0.0
    stream_ids = np.asarray(stream_ids)
    order = np.lexsort((np.arange(n),) + tuple(key[:, d] for d in reversed(range(key.shape[1]))) + (stream_ids,))
    a, b = order[:-1], order[1:]
    same = (stream_ids[a] == stream_ids[b]) & (key[a] == key[b]).all(axis=1)
    out[a[same]] = b[same]
    return out


def erase_loops(t1: np.ndarray, t2: np.ndarray, revisits: np.ndarray) -> np.ndarray:
    """Loop-erased hindsight: each t1 moved on to the last row at or before t2 that starts
    from the same state as t1 (``revisits`` from ``next_revisits``). The steps between
    went round in a loop back to where t1 started, so the action taken at t1 was no way
    towards next_state[t2]; the action taken when the robot left that state for the last
    time is."""
    t = np.asarray(t1, dtype=np.int64).copy()
    t2 = np.asarray(t2)
    while True:
        nxt = revisits[t]
        go = (nxt >= 0) & (nxt <= t2)
        if not go.any():
            return t
        t[go] = nxt[go]


def relabel_batch(states: np.ndarray, actions: np.ndarray, next_states: np.ndarray, ends: np.ndarray,
                  window: int, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state, relabelled goal, action) triples for supervised goal-reaching."""
    t1, t2 = hindsight_indices(ends, window, batch, rng)
    return states[t1], next_states[t2], actions[t1]


def remove_stationary(states: np.ndarray, next_states: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Mask of steps that moved the robot: a step whose next state equals its state
    (a no-op, a push against a wall) is redundant and not stored."""
    return np.linalg.norm(np.asarray(next_states) - np.asarray(states), axis=-1) > tol


def already_reached(states: np.ndarray, goals: np.ndarray, goal_index: np.ndarray | None, radius: float) -> np.ndarray:
    """Mask of the goals whose goal dimensions (``goal_index``; all when None) lie within
    ``radius`` of the states' (one state for all goals, or one per goal): a goal reached
    where the state is, before any further action."""
    gap = np.asarray(goals, dtype=np.float64) - np.asarray(states, dtype=np.float64)
    if goal_index is not None:
        gap = gap[..., goal_index]
    return np.linalg.norm(gap, axis=-1) < radius
