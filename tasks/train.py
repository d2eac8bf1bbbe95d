"""Training tasks: ``train_policy``, ``train_proximity`` and ``train_density``.

Each warm-starts from the previous round's checkpoint in the store, trains on what the
store holds now, and writes the checkpoint for this round. A round whose checkpoint
exists already is not trained again (idempotent after a crash): it returns the metrics
recorded when it was trained (``tasks.records``)."""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from envs import JITTER_HOOKS, env_made_moves, jitter_checks
from gear_core.parts import reachability_part
from gear_core.policy import GoalPolicy, split_blocked, train_policy as gcsl_train
from gear_core.relabel import episode_streams, remove_stationary
from gear_core.proximity import ProximityModel, train_proximity as bt_train
from infra.checkpoints import density_to_bytes, policy_to_bytes, proximity_to_bytes
from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.shards import labels_to_arrays
from tasks.buffer import Buffer, frame_states, load_buffer, stream_ids
from tasks.context import RunContext, configure_torch
from tasks.models import load_latest_density, load_latest_policy, load_latest_proximity
from tasks.records import record_name, recorded_metrics, write_metrics_record


def resumed_adam(model: torch.nn.Module, lr: float, checkpoint: dict | None) -> torch.optim.Adam:
    """Adam over the model, with the optimiser state of the previous checkpoint if any."""
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    if checkpoint is not None and checkpoint.get("optimizer"):
        optimizer.load_state_dict(checkpoint["optimizer"])
    return optimizer


def jitter_hooks(c) -> dict:
    """The env's checks of jittered states that the run's policy config turns on."""
    keeps, nowhere, slid, short = jitter_checks(c.env, JITTER_HOOKS)
    keeps = keeps if c.policy.jitter_checked else None
    if c.policy.jitter_into_walls and short is not None:  # every move into a wall, in part too
        into_wall = short
    else:
        into_wall = nowhere if c.policy.jitter_blocked else None
    return {"jitter_keeps": keeps, "goes_nowhere": into_wall if keeps is not None else None,
            "slid_moves": slid if keeps is not None and c.policy.jitter_slides else None}


@task(name="train_policy", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def train_policy(ctx: RunContext, round_index: int) -> dict:
    store, c = ctx.store, ctx.config
    key, record = store.checkpoint_key("policy", round_index), record_name("train_policy", round_index)
    if store.store.exists(key):
        return {"skipped": True, "metrics": recorded_metrics(store, record)}
    if c.learner == "ppo":  # the RL baselines' on-policy update (tasks.train_onpolicy)
        from tasks.train_onpolicy import train_ppo_policy

        return train_ppo_policy(ctx, round_index)
    started = time.perf_counter()
    configure_torch()
    spec = ctx.spec
    policy, ck = load_latest_policy(ctx, upto_round=round_index - 1, with_checkpoint=True, weights="trained")
    if policy is None:
        policy = GoalPolicy(spec.low, spec.high, spec.n_actions, c.policy, ctx.seed_for("policy-init", 0),
                            **spec.network_layout)
    ema = None
    ema_decay = c.policy_ema_decay(spec.ema_decay)
    if ema_decay > 0:
        ema = copy.deepcopy(policy)
        if ck is not None and ck.get("ema") is not None:
            ema.load_state_dict(ck["ema"])
    optimizer = resumed_adam(policy, c.policy.lr, ck)
    buf: Buffer = load_buffer(store, spec.state_dim, upto_round=round_index, keep_demos=c.demos > 0)
    torch.manual_seed(ctx.seed_for("policy-torch", round_index))
    rng = np.random.default_rng(ctx.seed_for("policy", round_index))
    moved, blocked = split_blocked(buf.states, buf.next_states)  # steps that did not move: never relabelled
    streams = episode_streams(buf.stream_ids, buf.episodes) if c.policy.relabel_within_episode else buf.stream_ids
    rows = (buf.states, buf.actions, buf.next_states, streams, buf.teleop)
    if len(blocked):  # (without blocked steps, keep_blocked off, the buffer is used as it is: no copy a round)
        rows = tuple(a[moved] for a in rows)
    states, actions, next_states, streams, teleop = rows
    renamed = None
    if c.policy.name_made_moves:  # each step trained on the move it made (a slid diagonal: the straight one)
        stored = actions
        actions = env_made_moves(c.env)(states, actions, next_states)
        renamed = float(np.mean(actions != stored)) if len(stored) else 0.0
    policy_config = replace(c.policy, state_jitter=c.policy_state_jitter_in_round(spec.state_jitter, round_index),
                            ema_decay=ema_decay, blocked_weight=c.policy_blocked_weight(spec.blocked_weight))
    metrics = gcsl_train(policy, optimizer, states, actions, next_states, streams, policy_config, rng, ema=ema,
                         teleop=teleop, blocked_states=buf.states[blocked], blocked_actions=buf.actions[blocked],
                         goal_index=spec.goal_index, jitter_index=spec.jitter_index,
                         jitter_source=spec.jitter_source, **jitter_hooks(c))
    if renamed is not None:
        metrics["policy_moves_renamed"] = renamed  # the share of the relabelled rows trained on another action
    metrics["policy_ema_decay"] = float(ema_decay)  # the decay the acting average was updated with
    metrics["buffer_rows"] = float(len(buf))
    metrics["buffer_blocked_rows"] = float(len(blocked))
    metrics["time_train_policy_s"] = time.perf_counter() - started
    metrics = write_metrics_record(store, record, metrics)
    store.store.put_bytes(key, policy_to_bytes(policy, optimizer, c.env, c.policy, ctx.seed_for("policy-init", 0),
                                               ema=ema))
    crash_point("train_policy.after_checkpoint")
    return {"skipped": False, "metrics": metrics}


@task(name="train_proximity", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def train_proximity(ctx: RunContext, round_index: int) -> dict:
    """Bradley-Terry on every label that has arrived so far; never waits for more."""
    store, c = ctx.store, ctx.config
    key, record = store.checkpoint_key("proximity", round_index), record_name("train_proximity", round_index)
    if store.store.exists(key):
        return {"skipped": True, "metrics": recorded_metrics(store, record)}
    started = time.perf_counter()
    labels = store.read_labels()
    s_i, s_j, goals, y = labels_to_arrays(labels)
    if len(y) == 0:
        return {"skipped": True, "metrics": {"labels_used": 0.0}}
    configure_torch()
    spec = ctx.spec
    model, ck = load_latest_proximity(ctx, upto_round=round_index - 1, with_checkpoint=True)
    if model is None:
        model = ProximityModel(spec.low, spec.high, c.proximity, ctx.seed_for("proximity-init", 0), **spec.network_layout)
    optimizer = resumed_adam(model, c.proximity.lr, ck)
    torch.manual_seed(ctx.seed_for("proximity-torch", round_index))
    rng = np.random.default_rng(ctx.seed_for("proximity", round_index))
    metrics = bt_train(model, optimizer, s_i, s_j, goals, y, c.proximity, rng)
    metrics["labels_used"] = float(len(labels))
    metrics["labels_unknown"] = float((labels["answer"] == "unknown").sum())
    metrics["time_train_proximity_s"] = time.perf_counter() - started
    metrics = write_metrics_record(store, record, metrics)
    store.store.put_bytes(key, proximity_to_bytes(model, optimizer, c.env, c.proximity, ctx.seed_for("proximity-init", 0)))
    crash_point("train_proximity.after_checkpoint")
    return {"skipped": False, "metrics": metrics}


@task(name="train_density", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def train_density(ctx: RunContext, round_index: int) -> dict:
    """Adds the shards (of every collector) not counted yet to the previous round's
    reachability model (any part registered in gear_core.parts: the run's
    ``reachability``) and fits it; each shard is a stream of its own, so no window pair
    crosses robots."""
    store, c = ctx.store, ctx.config
    key, record = store.checkpoint_key("density", round_index), record_name("train_density", round_index)
    if store.store.exists(key):
        return {"skipped": True, "metrics": recorded_metrics(store, record)}
    started = time.perf_counter()
    spec = ctx.spec
    density, counted = load_latest_density(ctx, upto_round=round_index - 1, with_counted=True)
    if density is None:
        density, counted = reachability_part(c.reachability).create(spec, c.density, ctx.seed_for("density-init", 0)), []
    done = set(counted)
    new = [k for k in store.shards() if k.round <= round_index and k not in done]
    added = 0
    for k in new:
        df = store.read_shard(k)
        s, ns = frame_states(df, "obs", spec.state_dim), frame_states(df, "next_obs", spec.state_dim)
        moved = remove_stationary(s, ns)  # steps that did not move the robot reach nothing: not counted
        added += density.add_streams(s[moved], ns[moved], stream_ids(df)[moved], c.density.window)
    fitted = density.fit(np.random.default_rng(ctx.seed_for("density", round_index))) if added else {}
    metrics = write_metrics_record(store, record, {
        **density.summary(), **{f"density_{k}": float(v) for k, v in fitted.items()},
        "density_pairs_added": float(added), "time_train_density_s": time.perf_counter() - started})
    store.store.put_bytes(key, density_to_bytes(density, sorted(set(counted) | set(new)), part=c.reachability))
    crash_point("train_density.after_checkpoint")
    return {"skipped": False, "metrics": metrics}
