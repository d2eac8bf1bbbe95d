"""Autoregressive reachability density p_psi(s, g_sub) over discretised state cells.

The pair x = (s, g) (2 d dimensions for a d-dimensional state) is modelled as a
distribution over the same grid of cells the tabular density counts on (each state
dimension cut into ``bins`` equal cells of [state_low, state_high]), factorised over
its dimensions:

    p(x) = prod_k p(b_k | b_<k),   b_k the cell index of x_k,

each conditional a categorical over the cells of dimension k, computed by a small MLP
of its own (the paper's "one MLP per dimension") from Fourier features of the cell
centres of the dimensions before it (the first is a learnt marginal). The
conditioning is on cell centres, not on the raw values, so the model is a proper
distribution over the cell pairs: its masses sum to 1 over the grid, and the
maximum-likelihood optimum is the empirical frequency of each cell pair, i.e. the
tabular density's count divided by the pairs counted.

It is trained by maximum likelihood (cross-entropy of each conditional on the cell
index) on the same window pairs the tabular density counts: (states[t1],
next_states[t2]) with t1 <= t2 < t1 + window inside one stream, drawn uniformly over
all pairs added so far; training continues across rounds (the optimiser is kept).

Reachability: the expected number of window pairs in a cell pair is
p(cell(s), cell(c)) * pairs seen; a candidate c is reachable from s when that is at
least epsilon. That is the tabular rule (count >= epsilon) with the count replaced by
its model estimate, so the same epsilon means the same thing for both densities. (The
GEAR code's rule for its density, exp(logp) * total_steps > 0.01, and the paper's 0.25
are on their own scale; here epsilon is in window pairs, as for the tabular one.)

Why a chain of MLPs and not one masked network (MADE): the Fourier features mix every
input dimension (sin(pi (W x + b)) with a dense W), so under a MADE mask they would
need a masked W of their own; a chain gives conditional k exactly x_<k and reuses
``FourierFeatures`` as it is. With 4-8 dimensions the chain's loop costs little.
"""

from __future__ import annotations

import io
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from gear_core.config import AutoregressiveDensityConfig  # noqa: F401  (configs live in gear_core.config)
from gear_core.networks import FourierFeatures
from gear_core.relabel import stream_ends

FORMAT = "gear-ar-density-1"
_MAX_BINS = 32767  # cells are stored as int16


class _Conditional(nn.Module):
    """Logits of p(b_k | b_<k) from the encoded cell centres of the dimensions before k
    (a learnt vector when there are none)."""

    def __init__(self, in_dim: int, n_bins: int, config: AutoregressiveDensityConfig, gen: torch.Generator) -> None:
        super().__init__()
        if in_dim == 0:
            self.marginal = nn.Parameter(torch.zeros(n_bins))
            self.net = None
            return
        layers: list[nn.Module] = []
        width = in_dim
        if config.fourier_scale > 0:
            layers.append(FourierFeatures(in_dim, config.fourier_scale, gen))
            width = in_dim * config.fourier_scale
        for h in config.hidden:
            layers += [_linear(width, h, gen, gain=math.sqrt(2)), nn.ReLU()]
            width = h
        layers.append(_linear(width, n_bins, gen, gain=0.01))  # starts near uniform
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            return self.marginal.expand(z.shape[0], -1)
        return self.net(z)


def _linear(fan_in: int, fan_out: int, gen: torch.Generator, gain: float) -> nn.Linear:
    """A linear layer with seeded Kaiming-uniform weights scaled by ``gain`` and zero bias."""
    layer = nn.Linear(fan_in, fan_out)
    with torch.no_grad():
        bound = gain * math.sqrt(3.0 / fan_in)
        layer.weight.copy_((torch.rand(fan_out, fan_in, generator=gen) * 2 - 1) * bound)
        layer.bias.zero_()
    return layer


class AutoregressiveDensity:
    """p(cell(s), cell(g)) as a chain of categoricals; pairs added with ``add_streams``
    (or ``add_pairs``), trained with ``fit``, queried with ``log_prob``,
    ``expected_count`` and ``reachable``."""

    def __init__(self, state_low: np.ndarray, state_high: np.ndarray, config: AutoregressiveDensityConfig,
                 seed: int, periodic_dims: tuple[int, ...] = ()) -> None:
        self.low = np.asarray(state_low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(state_high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape or not (self.high > self.low).all():
            raise ValueError(f"state_high {self.high.tolist()} must lie above state_low {self.low.tolist()} "
                             f"in every dimension (same length)")
        d = len(self.low)
        self.config = config
        self.seed = int(seed)
        self.bins = np.asarray(config.bins_for(d), dtype=np.int64)
        self.periodic_dims = tuple(sorted(set(int(i) for i in periodic_dims)))
        if any(not 0 <= i < d for i in self.periodic_dims):
            raise ValueError(f"periodic_dims {periodic_dims!r} must be state dimensions in [0, {d})")
        # the 2d dimensions of x = (s, g): cells and encoding widths (a periodic one is cos, sin)
        self._x_bins = np.concatenate([self.bins, self.bins])
        periodic_x = [i in self.periodic_dims for i in range(d)] * 2
        self._x_periodic = torch.tensor(periodic_x)
        widths = np.where(periodic_x, 2, 1)
        self._prefix = np.concatenate([[0], np.cumsum(widths)]).astype(int)
        gen = torch.Generator().manual_seed(self.seed)
        self.model = nn.ModuleList(_Conditional(int(self._prefix[k]), int(self._x_bins[k]), config, gen)
                                   for k in range(2 * d))
        # Adam is built at the first fit (its first construction in a process costs seconds
        # here, and a density loaded only to be queried never needs it)
        self._optimizer: torch.optim.Adam | None = None
        self._optimizer_state: dict | None = None  # loaded from bytes, not applied yet
        self.total_pairs = 0
        self.fit_steps = 0
        # rows added so far: cells of states and next_states, and how many window pairs start at each row
        self._from_cells = np.zeros((0, d), dtype=np.int16)
        self._to_cells = np.zeros((0, d), dtype=np.int16)
        self._reach = np.zeros(0, dtype=np.int64)

    @property
    def state_dim(self) -> int:
        return len(self.low)

    # ---- cells --------------------------------------------------------------------------
    def cell_indices(self, states: np.ndarray) -> np.ndarray:
        """(n, d) cell index per dimension (states outside the bounds go to the edge
        cell), the same cells as ``TabularDensity`` with the same bounds and bins."""
        s = np.atleast_2d(np.asarray(states, dtype=np.float64))
        if s.shape[-1] != self.state_dim:
            raise ValueError(f"states must have {self.state_dim} dimensions, got shape {s.shape}")
        frac = (s - self.low) / (self.high - self.low)
        return np.clip(np.floor(frac * self.bins).astype(np.int64), 0, self.bins - 1)

    def _encode(self, x_cells: torch.Tensor) -> torch.Tensor:
        """Cell centres of x normalised to [-1, 1]; a periodic dimension as (cos, sin)."""
        bins = torch.as_tensor(self._x_bins, dtype=torch.float32)
        z = (x_cells.float() + 0.5) / bins * 2 - 1
        cols = []
        for k in range(z.shape[1]):
            if self._x_periodic[k]:
                cols += [torch.cos(math.pi * z[:, k]), torch.sin(math.pi * z[:, k])]
            else:
                cols.append(z[:, k])
        return torch.stack(cols, dim=1)

    def _log_prob_cells(self, x_cells: torch.Tensor) -> torch.Tensor:
        """log p(x) of (n, 2d) cell indices, summed over the chain of conditionals."""
        z = self._encode(x_cells)
        total = torch.zeros(x_cells.shape[0])
        for k, cond in enumerate(self.model):
            logits = cond(z[:, : self._prefix[k]])
            total = total + torch.log_softmax(logits, dim=-1).gather(1, x_cells[:, k : k + 1]).squeeze(1)
        return total

    # ---- data ---------------------------------------------------------------------------
    def add_streams(self, states: np.ndarray, next_states: np.ndarray, stream_ids: np.ndarray, window: int) -> int:
        """Add every (states[t1], next_states[t2]) pair with t1 <= t2 < t1 + window
        inside a stream (streams never pair across calls). Returns the pairs added."""
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise ValueError(f"window must be a positive integer (stored steps), got {window!r}")
        n = len(states)
        if len(next_states) != n or len(stream_ids) != n:
            raise ValueError(f"states, next_states and stream_ids must have the same length, got "
                             f"{n}, {len(next_states)}, {len(stream_ids)}")
        if n == 0:
            return 0
        reach = np.minimum(int(window), stream_ends(stream_ids) - np.arange(n) + 1)
        self._from_cells = np.concatenate([self._from_cells, self.cell_indices(states).astype(np.int16)])
        self._to_cells = np.concatenate([self._to_cells, self.cell_indices(next_states).astype(np.int16)])
        self._reach = np.concatenate([self._reach, reach])
        added = int(reach.sum())
        self.total_pairs += added
        return added

    def add_pairs(self, from_states: np.ndarray, to_states: np.ndarray) -> int:
        """Add the pairs (from_states[i], to_states[i]) as they are."""
        n = len(from_states)
        return self.add_streams(from_states, to_states, np.arange(n), window=1)

    def sample_pairs(self, rng: np.random.Generator, batch: int) -> np.ndarray:
        """(batch, 2d) cell indices of window pairs drawn uniformly over all pairs added."""
        if self.total_pairs == 0:
            raise ValueError("the density has no pairs to fit: add streams first")
        cum = np.cumsum(self._reach)
        u = rng.integers(0, self.total_pairs, size=batch)
        t1 = np.searchsorted(cum, u, side="right")
        t2 = t1 + (u - (cum[t1] - self._reach[t1]))
        return np.concatenate([self._from_cells[t1], self._to_cells[t2]], axis=1).astype(np.int64)

    # ---- training -----------------------------------------------------------------------
    def fit(self, rng: np.random.Generator, steps: int | None = None) -> dict[str, float]:
        """``steps`` (default ``config.steps_per_fit``) Adam steps of mean negative
        log-likelihood on batches of ``config.batch_size`` pairs. Returns the mean NLL
        (nats a pair) of the first and the last tenth of the steps."""
        steps = self.config.steps_per_fit if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        losses = []
        optimizer = self._adam()
        self.model.train()
        for _ in range(steps):
            x = torch.from_numpy(self.sample_pairs(rng, self.config.batch_size))
            loss = -self._log_prob_cells(x).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        self.fit_steps += steps
        tenth = max(1, steps // 10)
        return {"nll_first": float(np.mean(losses[:tenth])), "nll_last": float(np.mean(losses[-tenth:])),
                "steps": float(steps)}

    def _adam(self) -> torch.optim.Adam:
        if self._optimizer is None:
            self._optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)
            if self._optimizer_state is not None:
                self._optimizer.load_state_dict(self._optimizer_state)
                self._optimizer_state = None
        return self._optimizer

    # ---- queries ------------------------------------------------------------------------
    @torch.no_grad()
    def log_prob(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """log p(cell(s), cell(g)) of each pair (natural log of the mass of the cell
        pair), with ``states`` broadcast against ``goals``."""
        g = np.atleast_2d(np.asarray(goals, dtype=np.float64))
        s = np.broadcast_to(np.atleast_2d(np.asarray(states, dtype=np.float64)), g.shape)
        x = torch.from_numpy(np.concatenate([self.cell_indices(s), self.cell_indices(g)], axis=1))
        self.model.eval()
        out = [self._log_prob_cells(x[i : i + 65536]) for i in range(0, len(x), 65536)]
        return torch.cat(out).double().numpy() if out else np.zeros(0)

    def expected_count(self, from_states: np.ndarray, to_states: np.ndarray) -> np.ndarray:
        """The model's estimate of the tabular count: p(cell pair) * pairs seen."""
        return np.exp(self.log_prob(from_states, to_states)) * self.total_pairs

    def reachable(self, state: np.ndarray, candidates: np.ndarray, threshold: float) -> np.ndarray:
        """Mask of candidates reachable from ``state``: expected count >= threshold."""
        return self.expected_count(state, candidates) >= threshold

    def summary(self) -> dict[str, float]:
        """Logged each round: the window pairs seen and the gradient steps taken."""
        return {"density_pairs": float(self.total_pairs), "density_fit_steps": float(self.fit_steps)}

    # ---- (de)serialisation as bytes -----------------------------------------------------
    def to_bytes(self) -> bytes:
        """Weights, optimiser state, config and the pairs added (as cells), so that a
        loaded density answers the same and trains on as this one would."""
        buf = io.BytesIO()
        torch.save({
            "format": FORMAT, "config": asdict(self.config), "seed": self.seed,
            "state_low": self.low.tolist(), "state_high": self.high.tolist(), "periodic_dims": list(self.periodic_dims),
            "model": self.model.state_dict(),
            "optimizer": self._optimizer.state_dict() if self._optimizer is not None else self._optimizer_state,
            "total_pairs": self.total_pairs, "fit_steps": self.fit_steps,
            "from_cells": torch.from_numpy(self._from_cells), "to_cells": torch.from_numpy(self._to_cells),
            "reach": torch.from_numpy(self._reach),
        }, buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "AutoregressiveDensity":
        try:
            blob = torch.load(io.BytesIO(data), weights_only=True)
        except Exception as exc:  # torch raises several kinds for bytes that are no checkpoint
            raise ValueError(f"not an autoregressive density checkpoint ({type(exc).__name__}: {exc})") from exc
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
            raise ValueError(f"not an autoregressive density checkpoint: format {found!r}, expected {FORMAT!r}")
        config = AutoregressiveDensityConfig(**blob["config"])
        dens = cls(np.array(blob["state_low"]), np.array(blob["state_high"]), config, blob["seed"],
                   tuple(blob["periodic_dims"]))
        dens.model.load_state_dict(blob["model"])
        dens._optimizer_state = blob["optimizer"]
        dens.total_pairs = int(blob["total_pairs"])
        dens.fit_steps = int(blob["fit_steps"])
        dens._from_cells = blob["from_cells"].numpy().copy()
        dens._to_cells = blob["to_cells"].numpy().copy()
        dens._reach = blob["reach"].numpy().copy()
        return dens
