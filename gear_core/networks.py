"""Building blocks: trainable Fourier features and an MLP over normalised inputs."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from gear_core.config import NetworkConfig


class FourierFeatures(nn.Module):
    """x (d) -> sin(pi (W x + b)) with W (scale*d x d) ~ N(0, (0.5/d)^2) trainable and
    b ~ U(-1, 1): the paper's input encoding, which lets a small MLP represent the sharp
    changes of a policy or distance near walls."""

    def __init__(self, in_dim: int, scale: int, generator: torch.Generator) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, scale * in_dim)
        with torch.no_grad():
            self.linear.weight.copy_(torch.randn(scale * in_dim, in_dim, generator=generator) * (0.5 / in_dim))
            self.linear.bias.copy_(torch.rand(scale * in_dim, generator=generator) * 2 - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(math.pi * self.linear(x))


class GoalConditionedMLP(nn.Module):
    """f(s, g): normalises s and g to [-1, 1] with the env's bounds, encodes them with
    Fourier features and maps them through a ReLU MLP (orthogonal init) to ``out_dim``."""

    def __init__(self, state_low: np.ndarray, state_high: np.ndarray, out_dim: int, config: NetworkConfig,
                 seed: int) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(int(seed))
        d = len(state_low)
        self.register_buffer("center", torch.tensor((np.asarray(state_high) + np.asarray(state_low)) / 2, dtype=torch.float32))
        self.register_buffer("half_range", torch.tensor(np.maximum((np.asarray(state_high) - np.asarray(state_low)) / 2, 1e-6), dtype=torch.float32))
        in_dim = 2 * d
        layers: list[nn.Module] = []
        if config.fourier_scale > 0:
            layers.append(FourierFeatures(in_dim, config.fourier_scale, gen))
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

    def forward(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        s = (states - self.center) / self.half_range
        g = (goals - self.center) / self.half_range
        return self.net(torch.cat([s, g], dim=-1))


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
