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
from gear_core.config import ClassifierConfig, NetworkConfig, PolicyConfig, PPOConfig, ProximityConfig
from gear_core.density import TabularDensity
from gear_core.onpolicy import PPOGoalPolicy
from gear_core.parts import reachability_part
from gear_core.policy import GoalPolicy
from gear_core.proximity import ProximityModel
from gear_core.vice import SuccessClassifier
from infra.shards import ShardKey


def _to_bytes(obj: dict) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _from_bytes(data: bytes) -> dict:
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _net_dict(net: NetworkConfig, model: torch.nn.Module) -> dict:
    layout = model.model.layout  # the input layout the network was built with
    return {"hidden": list(net.hidden), "fourier_scale": net.fourier_scale, "fourier_std": net.fourier_std,
            "periodic_dims": list(layout["periodic_dims"]), "goal_dims": list(layout["goal_dims"])}


def _layout(ck: dict) -> dict[str, tuple[int, ...]]:
    """The input layout the checkpoint's network was built with (checkpoints from before
    the layout was stored: the env's current one)."""
    net = ck["network"]
    if "goal_dims" in net:
        return {"periodic_dims": tuple(net["periodic_dims"]), "goal_dims": tuple(net["goal_dims"])}
    return env_spec(ck["env"]).network_layout


def _load_weights(model: torch.nn.Module, weights: dict, ck: dict) -> None:
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise ValueError(f"a {ck['kind']} checkpoint of env {ck['env']!r} does not fit the network this code builds "
                         f"for it (the env's input layout changed since it was written; start a new run): "
                         f"{str(exc).splitlines()[-1].strip()}") from exc


def policy_to_bytes(policy: GoalPolicy | PPOGoalPolicy, optimizer, env_name: str, config: PolicyConfig, seed: int,
                    ema: GoalPolicy | None = None) -> bytes:
    """A policy checkpoint; a PPO policy (``learner=ppo``) is written by ``ppo_policy_to_bytes``
    (``optimizer``: its optimiser's state dict, or None)."""
    if isinstance(policy, PPOGoalPolicy):
        return ppo_policy_to_bytes(policy, optimizer, env_name, seed)
    return _to_bytes({"kind": "policy", "env": env_name, "network": _net_dict(config.network, policy), "seed": seed,
                      "model": policy.state_dict(), "ema": ema.state_dict() if ema is not None else None,
                      "optimizer": optimizer.state_dict() if optimizer else None})


def ppo_policy_to_bytes(policy: PPOGoalPolicy, optimizer_state: dict | None, env_name: str, seed: int) -> bytes:
    """The PPO policy's weights (SB3's actor-critic state dict), its optimiser's state and
    its config: no pickled SB3 object, so it loads with ``weights_only=True``."""
    config = {k: (list(v) if isinstance(v, tuple) else v) for k, v in policy.config.__dict__.items()}
    return _to_bytes({"kind": "policy", "learner": "ppo", "env": env_name, "seed": seed, "ppo": config,
                      "layout": {k: list(v) for k, v in policy.layout.items()}, "model": policy.state_dict(),
                      "optimizer": optimizer_state})


def _ppo_policy(ck: dict) -> PPOGoalPolicy:
    spec = env_spec(ck["env"])
    cfg = dict(ck["ppo"], hidden=tuple(ck["ppo"]["hidden"]))
    layout = {k: tuple(v) for k, v in ck["layout"].items()}
    policy = PPOGoalPolicy(spec.low, spec.high, spec.n_actions, PPOConfig(**cfg), int(ck["seed"]), **layout)
    try:
        policy.load_state_dict(ck["model"])
    except RuntimeError as exc:
        raise ValueError(f"a PPO policy checkpoint of env {ck['env']!r} does not fit the network this code builds: "
                         f"{str(exc).splitlines()[-1].strip()}") from exc
    return policy


def policy_from_bytes(data: bytes, config: PolicyConfig | None = None,
                      weights: str = "acting") -> tuple[GoalPolicy | PPOGoalPolicy, dict]:
    """(policy, raw checkpoint dict). The network shape comes from the checkpoint.
    ``weights="acting"`` gives the policy that acts (the moving average when the
    checkpoint has one), ``"trained"`` the optimiser's weights. A PPO checkpoint
    (``learner: ppo``) gives a ``PPOGoalPolicy`` (one set of weights)."""
    if weights not in ("acting", "trained"):
        raise ValueError(f"weights must be 'acting' or 'trained', got {weights!r}")
    ck = _from_bytes(data)
    if ck.get("kind") != "policy":
        raise ValueError(f"not a policy checkpoint (kind={ck.get('kind')!r})")
    if ck.get("learner") == "ppo":
        return _ppo_policy(ck), ck
    spec = env_spec(ck["env"])
    net = NetworkConfig(hidden=tuple(ck["network"]["hidden"]), fourier_scale=ck["network"]["fourier_scale"])
    cfg = PolicyConfig(network=net) if config is None else config
    policy = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, int(ck["seed"]), **_layout(ck))
    use_ema = weights == "acting" and ck.get("ema") is not None
    _load_weights(policy, ck["ema"] if use_ema else ck["model"], ck)
    policy.eval()
    return policy, ck


def _scalar_to_bytes(kind: str, model, optimizer, env_name: str, network: NetworkConfig, seed: int) -> bytes:
    return _to_bytes({"kind": kind, "env": env_name, "network": _net_dict(network, model), "seed": seed,
                      "model": model.state_dict(), "optimizer": optimizer.state_dict() if optimizer else None})


def _scalar_from_bytes(data: bytes, kind: str, what: str, build) -> tuple[object, dict]:
    """A goal-conditioned scalar model (``build(spec, network, seed, layout)``) and its
    raw checkpoint, refused unless the checkpoint's ``kind`` is ``kind``."""
    ck = _from_bytes(data)
    if ck.get("kind") != kind:
        raise ValueError(f"not a {what} checkpoint (kind={ck.get('kind')!r})")
    net = NetworkConfig(hidden=tuple(ck["network"]["hidden"]), fourier_scale=ck["network"]["fourier_scale"])
    model = build(env_spec(ck["env"]), net, int(ck["seed"]), _layout(ck))
    _load_weights(model, ck["model"], ck)
    model.eval()
    return model, ck


def proximity_to_bytes(model: ProximityModel, optimizer, env_name: str, config: ProximityConfig, seed: int) -> bytes:
    return _scalar_to_bytes("proximity", model, optimizer, env_name, config.network, seed)


def proximity_from_bytes(data: bytes) -> tuple[ProximityModel, dict]:
    return _scalar_from_bytes(data, "proximity", "proximity", lambda spec, net, seed, layout: ProximityModel(
        spec.low, spec.high, ProximityConfig(network=net), seed, **layout))


def classifier_to_bytes(model: SuccessClassifier, optimizer, env_name: str, config: ClassifierConfig, seed: int) -> bytes:
    return _scalar_to_bytes("classifier", model, optimizer, env_name, config.network, seed)


def classifier_from_bytes(data: bytes) -> tuple[SuccessClassifier, dict]:
    return _scalar_from_bytes(data, "classifier", "success classifier", lambda spec, net, seed, layout: SuccessClassifier(
        spec.low, spec.high, ClassifierConfig(network=net), seed, **layout))


def density_to_bytes(density, counted_shards: list[ShardKey], part: str = "tabular") -> bytes:
    """A reachability model of the registered ``part`` (gear_core.parts) with the shards
    it has counted; the model's own bytes are kept as they are."""
    payload = torch.frombuffer(bytearray(density.to_bytes()), dtype=torch.uint8)
    counted = [[int(k.round), int(k.collector)] for k in sorted(counted_shards)]
    return _to_bytes({"kind": "density", "part": part, "payload": payload, "counted_shards": counted})


def density_from_bytes(data: bytes, expected_part: str | None = None) -> tuple[object, list[ShardKey]]:
    """(density, the shards it has counted). A checkpoint from before the parts holds the
    tabular density's arrays; checkpoints from before collectors list bare round
    numbers: those are collector 0's shards. With ``expected_part``, a checkpoint of
    another part is refused."""
    ck = _from_bytes(data)
    if ck.get("kind") != "density":
        raise ValueError(f"not a density checkpoint (kind={ck.get('kind')!r})")
    part = ck.get("part", "tabular")
    if expected_part is not None and part != expected_part:
        raise ValueError(f"the density checkpoint holds a {part!r} density, the run's density.kind is {expected_part!r}")
    counted = [ShardKey(int(x)) if isinstance(x, int) else ShardKey(int(x[0]), int(x[1])) for x in ck["counted_shards"]]
    if "arrays" in ck:
        return TabularDensity.from_arrays({k: v.numpy() for k, v in ck["arrays"].items()}), counted
    return reachability_part(part).load(ck["payload"].numpy().tobytes()), counted
