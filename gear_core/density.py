"""Tabular reachability density p_psi(s, g_sub) over discretised state cells.

Every pair (state at t1, state reached after t2) with t1 <= t2 < t1 + window in one
stream is counted in the cell pair (cell(s_t1), cell(s_t2)). A candidate sub-goal c is
reachable from the current state s when count(cell(s), cell(c)) >= epsilon: the robot
has, often enough, got from where it is to there within a window of steps.

Counts are kept sparse (sorted int64 pair keys with their counts) so that states of
any dimension work, and all updates and queries are vectorised numpy.
"""

from __future__ import annotations

import io

import numpy as np

from gear_core.relabel import stream_ends


class TabularDensity:
    def __init__(self, low: np.ndarray, high: np.ndarray, bins: tuple[int, ...]) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.bins = np.asarray(bins, dtype=np.int64)
        if len(self.bins) != len(self.low) or (self.bins <= 0).any():
            raise ValueError(f"bins {tuple(bins)} must give a positive count per state dimension ({len(self.low)})")
        self.n_cells = int(np.prod(self.bins))
        self.keys = np.zeros(0, dtype=np.int64)
        self.counts = np.zeros(0, dtype=np.int64)
        self.total_pairs = 0

    def cells(self, states: np.ndarray) -> np.ndarray:
        """Flat cell index of each state (states outside the bounds go to the edge cell)."""
        s = np.atleast_2d(np.asarray(states, dtype=np.float64))
        frac = (s - self.low) / (self.high - self.low)
        idx = np.clip(np.floor(frac * self.bins).astype(np.int64), 0, self.bins - 1)
        return np.ravel_multi_index(idx.T, self.bins)

    def pair_keys(self, from_states: np.ndarray, to_states: np.ndarray) -> np.ndarray:
        return self.cells(from_states) * self.n_cells + self.cells(to_states)

    def add_pairs(self, keys: np.ndarray, weights: np.ndarray | None = None) -> None:
        """Merge counts of the given pair keys into the table."""
        keys = np.asarray(keys, dtype=np.int64)
        if keys.size == 0:
            return
        w = np.ones(len(keys), dtype=np.int64) if weights is None else np.asarray(weights, dtype=np.int64)
        all_keys = np.concatenate([self.keys, keys])
        all_w = np.concatenate([self.counts, w])
        uniq, inv = np.unique(all_keys, return_inverse=True)
        self.keys = uniq
        self.counts = np.bincount(inv, weights=all_w).astype(np.int64)
        self.total_pairs += int(w.sum())

    def add_streams(self, states: np.ndarray, next_states: np.ndarray, stream_ids: np.ndarray, window: int) -> int:
        """Count every (states[t1], next_states[t2]) pair with t1 <= t2 < t1 + window
        inside a stream. Returns the number of pairs added."""
        n = len(states)
        if n == 0:
            return 0
        ends = stream_ends(stream_ids)
        c_from = self.cells(states)
        c_to = self.cells(next_states)
        idx = np.arange(n)
        parts = []
        for k in range(window):
            ok = idx + k <= ends
            if not ok.any():
                break
            parts.append(c_from[ok] * self.n_cells + c_to[idx[ok] + k])
        keys = np.concatenate(parts)
        self.add_pairs(keys)
        return len(keys)

    def count(self, from_states: np.ndarray, to_states: np.ndarray) -> np.ndarray:
        """Pair counts, with from_states broadcast against to_states."""
        to = np.atleast_2d(to_states)
        fr = np.broadcast_to(np.atleast_2d(from_states), to.shape)
        q = self.pair_keys(fr, to)
        if self.keys.size == 0:
            return np.zeros(len(q), dtype=np.int64)
        pos = np.clip(np.searchsorted(self.keys, q), 0, len(self.keys) - 1)
        return np.where(self.keys[pos] == q, self.counts[pos], 0)

    def reachable(self, state: np.ndarray, candidates: np.ndarray, threshold: float) -> np.ndarray:
        """Mask of candidates reachable from ``state``: count >= threshold."""
        return self.count(state, candidates) >= threshold

    def fit(self, rng: np.random.Generator) -> dict[str, float]:
        """Nothing to fit: the counts are the model (the reachability-part interface)."""
        return {}

    def summary(self) -> dict[str, float]:
        return {"density_pairs": float(self.total_pairs), "density_cell_pairs": float(len(self.keys))}

    # ---- (de)serialisation as plain arrays ------------------------------------------------
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **self.to_arrays())
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "TabularDensity":
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            return cls.from_arrays(arrays)
        except (ValueError, KeyError, OSError) as exc:
            raise ValueError(f"not a tabular density ({type(exc).__name__}: {exc})") from exc

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"low": self.low, "high": self.high, "bins": self.bins, "keys": self.keys, "counts": self.counts,
                "total_pairs": np.asarray(self.total_pairs)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "TabularDensity":
        d = cls(arrays["low"], arrays["high"], tuple(int(b) for b in arrays["bins"]))
        d.keys = np.asarray(arrays["keys"], dtype=np.int64)
        d.counts = np.asarray(arrays["counts"], dtype=np.int64)
        d.total_pairs = int(arrays["total_pairs"])
        return d
