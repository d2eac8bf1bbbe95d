"""Building blocks: trainable Fourier features and an MLP over normalised inputs."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from gear_core.config import NetworkConfig


class FourierFeatures(nn.Module):
    """x (d) -> sin(pi (W x + b)) with W (scale*d x d) ~ N(0, std^2) trainable (std None:
    the paper's 0.5/d) and b ~ U(-1, 1): the paper's input encoding, which lets a small MLP
    represent the sharp changes of a policy or distance near walls."""

    def __init__(self, in_dim: int, scale: int, generator: torch.Generator, std: float | None = None) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, scale * in_dim)
        with torch.no_grad():
            self.linear.weight.copy_(torch.randn(scale * in_dim, in_dim, generator=generator)
                                     * (0.5 / in_dim if std is None else std))
            self.linear.bias.copy_(torch.rand(scale * in_dim, generator=generator) * 2 - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(math.pi * self.linear(x))


class GoalConditionedMLP(nn.Module):
    """f(s, g): normalises s and g to [-1, 1] with the env's bounds (a periodic
    dimension, whose bounds are one turn, becomes its cos and sin), keeps of g only
    ``goal_dims`` (all when empty), encodes them with Fourier features and maps them
    through a ReLU MLP (orthogonal init) to ``out_dim``."""

    def __init__(self, state_low: np.ndarray, state_high: np.ndarray, out_dim: int, config: NetworkConfig,
                 seed: int, periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(int(seed))
        d = len(state_low)
        self.register_buffer("center", torch.tensor((np.asarray(state_high) + np.asarray(state_low)) / 2, dtype=torch.float32))
        self.register_buffer("half_range", torch.tensor(np.maximum((np.asarray(state_high) - np.asarray(state_low)) / 2, 1e-6), dtype=torch.float32))
        periodic = set(int(i) for i in periodic_dims)
        goal_keep = sorted(set(int(i) for i in goal_dims)) or list(range(d))
        self.layout = {"periodic_dims": tuple(sorted(periodic)), "goal_dims": tuple(sorted(set(int(i) for i in goal_dims)))}
        # (linear columns, periodic columns) of a state and of a goal, fixed at build time
        self._state_cols = _split_columns(range(d), periodic)
        self._goal_cols = _split_columns(goal_keep, periodic)
        in_dim = sum(len(lin) + 2 * len(per) for lin, per in (self._state_cols, self._goal_cols))
        layers: list[nn.Module] = []
        if config.fourier_scale > 0:
            layers.append(FourierFeatures(in_dim, config.fourier_scale, gen, config.fourier_std))
            width = in_dim * config.fourier_scale
        else:
            width = in_dim
        for h in config.hidden:
            lin = nn.Linear(width, h)
            _orthogonal(lin, gen, gain=math.sqrt(2))
            layers += [lin, nn.ReLU()]
            width = h
        head = nn.Linear(width, out_dim)
        _orthogonal(head, gen, gain=0.01)
        layers.append(head)
        self.net = nn.Sequential(*layers)

    def encode(self, x: torch.Tensor, columns: tuple[list[int], list[int]] | None = None) -> torch.Tensor:
        """Normalised x; of ``columns`` (default: a state's) the linear ones as they are
        and the periodic ones as (cos, sin)."""
        return encode_columns(x, self.center, self.half_range, self._state_cols if columns is None else columns)

    def forward(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.encode(states), self.encode(goals, self._goal_cols)], dim=-1))


class GoalConditionedScalar(nn.Module):
    """One number per (state, goal) from a ``GoalConditionedMLP`` (the proximity model's
    distance, the success classifier's logit)."""

    def __init__(self, state_low, state_high, network: NetworkConfig, seed: int,
                 periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.model = GoalConditionedMLP(state_low, state_high, 1, network, seed, periodic_dims, goal_dims)

    def forward(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.model(states, goals).squeeze(-1)

    @torch.no_grad()
    def scores(self, states: np.ndarray, goals: np.ndarray) -> torch.Tensor:
        """The model's number for a batch of states (goals broadcast against them)."""
        s = np.atleast_2d(states)
        g = np.broadcast_to(np.asarray(goals, dtype=np.float64), s.shape)
        return self(as_tensor(s), as_tensor(np.ascontiguousarray(g)))


def encode_columns(x: torch.Tensor, center: torch.Tensor, half_range: torch.Tensor,
                   columns: tuple[list[int], list[int]]) -> torch.Tensor:
    """x normalised to [-1, 1] by (center, half_range); of ``columns`` (linear,
    periodic) the linear ones as they are and the periodic ones as (cos, sin)."""
    z = (x - center) / half_range
    linear, periodic = columns
    if not periodic and len(linear) == z.shape[-1]:
        return z
    angle = math.pi * z[..., periodic]
    return torch.cat([z[..., linear], torch.cos(angle), torch.sin(angle)], dim=-1)


def _split_columns(columns, periodic: set[int]) -> tuple[list[int], list[int]]:
    cols = list(columns)
    return [i for i in cols if i not in periodic], [i for i in cols if i in periodic]


def _orthogonal(layer: nn.Linear, gen: torch.Generator, gain: float) -> None:
    with torch.no_grad():
        rows, cols = layer.weight.shape
        a = torch.randn(max(rows, cols), min(rows, cols), generator=gen)
        q, r = torch.linalg.qr(a)
        q = q * torch.sign(torch.diagonal(r))
        if rows < cols:
            q = q.T
        layer.weight.copy_(gain * q[:rows, :cols])
        layer.bias.zero_()


def as_tensor(x: np.ndarray) -> torch.Tensor:
    a = np.asarray(x, dtype=np.float32)
    if not a.flags.writeable:
        a = a.copy()
    return torch.from_numpy(a)
