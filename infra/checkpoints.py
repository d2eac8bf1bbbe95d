"""Model checkpoints as bytes on a BlobStore (and so on disk, on S3, or in MLflow).

A checkpoint is a ``torch.save`` of a plain dict: the model's state dict, the optimiser's
state dict, the env name and the component config, so that ``load_*`` rebuilds the
exact model without the code that trained it. Loading uses ``weights_only=True``.
"""

from __future__ import annotations

import io

import numpy as np
import torch

from envs import env_spec
from gear_core.config import NetworkConfig, PolicyConfig, ProximityConfig
from gear_core.density import TabularDensity
from gear_core.policy import GoalPolicy
from gear_core.proximity import ProximityModel


def _to_bytes(obj: dict) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _from_bytes(data: bytes) -> dict:
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _net_dict(net: NetworkConfig) -> dict:
    return {"hidden": list(net.hidden), "fourier_scale": net.fourier_scale}


def policy_to_bytes(policy: GoalPolicy, optimizer, env_name: str, config: PolicyConfig, seed: int,
                    ema: GoalPolicy | None = None) -> bytes:
    return _to_bytes({"kind": "policy", "env": env_name, "network": _net_dict(config.network), "seed": seed,
                      "model": policy.state_dict(), "ema": ema.state_dict() if ema is not None else None,
                      "optimizer": optimizer.state_dict() if optimizer else None})


def policy_from_bytes(data: bytes, config: PolicyConfig | None = None, weights: str = "acting") -> tuple[GoalPolicy, dict]:
    """(policy, raw checkpoint dict). The network shape comes from the checkpoint.
    ``weights="acting"`` gives the policy that acts (the moving average when the
    checkpoint has one), ``"trained"`` the optimiser's weights."""
    if weights not in ("acting", "trained"):
        raise ValueError(f"weights must be 'acting' or 'trained', got {weights!r}")
    ck = _from_bytes(data)
    if ck.get("kind") != "policy":
        raise ValueError(f"not a policy checkpoint (kind={ck.get('kind')!r})")
    spec = env_spec(ck["env"])
    net = NetworkConfig(hidden=tuple(ck["network"]["hidden"]), fourier_scale=ck["network"]["fourier_scale"])
    cfg = PolicyConfig(network=net) if config is None else config
    policy = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, int(ck["seed"]), **spec.network_layout)
    use_ema = weights == "acting" and ck.get("ema") is not None
    policy.load_state_dict(ck["ema"] if use_ema else ck["model"])
    policy.eval()
    return policy, ck


def proximity_to_bytes(model: ProximityModel, optimizer, env_name: str, config: ProximityConfig, seed: int) -> bytes:
    return _to_bytes({"kind": "proximity", "env": env_name, "network": _net_dict(config.network), "seed": seed,
                      "model": model.state_dict(), "optimizer": optimizer.state_dict() if optimizer else None})


def proximity_from_bytes(data: bytes) -> tuple[ProximityModel, dict]:
    ck = _from_bytes(data)
    if ck.get("kind") != "proximity":
        raise ValueError(f"not a proximity checkpoint (kind={ck.get('kind')!r})")
    spec = env_spec(ck["env"])
    net = NetworkConfig(hidden=tuple(ck["network"]["hidden"]), fourier_scale=ck["network"]["fourier_scale"])
    model = ProximityModel(spec.low, spec.high, ProximityConfig(network=net), int(ck["seed"]), **spec.network_layout)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


def density_to_bytes(density: TabularDensity, counted_shards: list[int]) -> bytes:
    arrays = {k: torch.as_tensor(np.asarray(v)) for k, v in density.to_arrays().items()}
    return _to_bytes({"kind": "density", "arrays": arrays, "counted_shards": list(counted_shards)})


def density_from_bytes(data: bytes) -> tuple[TabularDensity, list[int]]:
    ck = _from_bytes(data)
    if ck.get("kind") != "density":
        raise ValueError(f"not a density checkpoint (kind={ck.get('kind')!r})")
    arrays = {k: v.numpy() for k, v in ck["arrays"].items()}
    return TabularDensity.from_arrays(arrays), list(ck["counted_shards"])
