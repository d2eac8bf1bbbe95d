"""The ``collect`` task: the robot explores for one round and a shard is written."""

from __future__ import annotations

import numpy as np
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from gear_core.exploration import ExplorerCarry, demonstrate, explore
from tasks.buffer import frame_states, load_buffer, shard_frame
from tasks.context import RunContext, configure_torch
from tasks.models import load_latest_density, load_latest_policy, load_latest_proximity


def steps_through_round(ctx: RunContext, round_index: int) -> int:
    """Env steps taken once round ``round_index`` is collected (round 0: warm start)."""
    c = ctx.config
    return c.warmup_steps + min(round_index * c.round_steps, max(c.steps - c.warmup_steps, 0))


def round_steps(ctx: RunContext, round_index: int) -> int:
    return steps_through_round(ctx, round_index) - (steps_through_round(ctx, round_index - 1) if round_index else 0)


@task(name="collect", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1)
def collect(ctx: RunContext, round_index: int) -> dict:
    """Explores ``round_steps`` env steps with the latest checkpoints and writes shard
    ``round_index`` (round 0: the teleoperated demos, then random steps). Idempotent:
    a shard already written is not collected again."""
    store = ctx.store
    if round_index in store.shard_ids():
        df = store.read_shard(round_index)
        return {"shard_id": round_index, "rows": len(df), "skipped": True, "metrics": {}}
    configure_torch()
    env = ctx.make_env()
    spec = env.spec_
    rng = np.random.default_rng(ctx.seed_for("collect", round_index))
    previous = [i for i in store.shard_ids() if i < round_index]
    if previous:
        last = store.read_shard(previous[-1]).iloc[-1]
        state = frame_states(last.to_frame().T, "next_obs", spec.state_dim)[0]
        env.reset(seed=ctx.seed_for("env", round_index), options={"state": state})
        carry = ExplorerCarry(direction=1 - int(last["direction"]), episode=int(last["episode"]) + 1)
    else:
        env.reset(seed=ctx.config.seed)
        carry = ExplorerCarry()
    n = round_steps(ctx, round_index)
    c = ctx.config
    if round_index == 0:
        policy = proximity = density = None
        candidates = None
    else:
        policy = load_latest_policy(ctx, upto_round=round_index - 1)
        proximity = load_latest_proximity(ctx, upto_round=round_index - 1) if c.uses_labels else None
        density = load_latest_density(ctx, upto_round=round_index - 1) if c.uses_density else None
        candidates = load_buffer(store, spec.state_dim, upto_shard=round_index - 1, keep_demos=c.demos > 0).next_states
    demo, demo_metrics = None, {}
    if round_index == 0 and c.demos:
        demo, carry, demo_stats = demonstrate(env, c.demos, carry, max_steps=n)
        n -= demo_stats.steps_taken
        demo_metrics = {"demo_trajectories": float(demo_stats.episodes), "demo_steps": float(demo_stats.steps_taken),
                        "demo_goals_reached": float(demo_stats.goals_reached)}
        if demo_stats.episodes < c.demos or n == 0:
            get_run_logger().warning(
                f"the {c.warmup_steps} warm-up steps ended the teleoperated demos after {demo_stats.episodes} of "
                f"{c.demos} trajectories (the last one possibly cut short); raise warmup_steps for all of them")
    out, carry, stats = explore(env, n, c.method, policy, proximity, density, c.density.threshold, candidates,
                                c.exploration, rng, carry)
    if demo is not None:
        out = {k: np.concatenate([demo[k], out[k]]) for k in out}
    store.write_shard(round_index, shard_frame(store.run_id, round_index, out, spec.state_dim))
    metrics = (stats.as_metrics() if stats.steps_taken else {}) | demo_metrics
    return {"shard_id": round_index, "rows": len(out["action"]), "skipped": False, "metrics": metrics}
