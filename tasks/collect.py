"""The ``collect`` task: one collector (robot) explores for one round and writes its shard."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from gear_core.relabel import remove_stationary
from gear_core.exploration import ExplorationStats, ExplorerCarry, demonstrate, explore
from gear_core.onpolicy import rollout
from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.progress import step_reporter
from infra.shards import ShardKey
from tasks.buffer import frame_states, load_buffer, shard_frame
from tasks.context import RunContext, configure_torch
from tasks.models import load_latest_density, load_latest_policy, load_latest_proximity
from tasks.records import record_name


def steps_through_round(ctx: RunContext, round_index: int) -> int:
    """Env steps of all collectors once round ``round_index`` is collected (round 0: warm start)."""
    return ctx.config.steps_through_round(round_index)


def last_shard_of(ctx: RunContext, collector: int, before_round: int) -> ShardKey | None:
    """The newest shard ``collector`` wrote before round ``before_round``: its own
    reset-free state continues from there."""
    store = ctx.store
    guess = ShardKey(before_round - 1, collector)
    if before_round > 0 and store.has_shard(guess):  # the usual case, without listing the store
        return guess
    mine = [k for k in store.shards() if k.collector == collector and k.round < before_round]
    return mine[-1] if mine else None


@task(name="collect", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1, retry_condition_fn=never_retry_corruption)
def collect(ctx: RunContext, round_index: int, collector: int = 0, policy_round: int | None = None) -> dict:
    """Collector ``collector`` explores its share of round ``round_index`` with the
    checkpoints of round ``policy_round`` (default: the previous round; round 0: the
    teleoperated demos, then random steps) and writes shard (round, collector).
    Idempotent: a shard already written is not collected again; what its collection
    measured (recorded just before the shard) is returned instead."""
    store = ctx.store
    key = ShardKey(round_index, collector)
    record = record_name("collect", round_index, collector)
    if store.has_shard(key):
        df = store.read_shard(key)
        done = store.read_record(record)
        if done is None:  # a shard written before records existed
            return {"shard": key, "rows": len(df), "skipped": True}
        return {"shard": key, "rows": len(df), "skipped": True, "stats": ExplorationStats(**done["stats"]),
                "demo_metrics": done["demo_metrics"], "seconds": done["seconds"]}
    started = time.perf_counter()
    crash_point("collect.start")
    configure_torch()
    env = ctx.make_env()
    spec = env.spec_
    c = ctx.config
    rng = np.random.default_rng(ctx.seed_for("collect", round_index, collector))
    previous = last_shard_of(ctx, collector, round_index)
    if previous is not None:
        last = store.read_shard(previous).iloc[-1]
        state = frame_states(last.to_frame().T, "next_obs", spec.state_dim)[0]
        env.reset(seed=ctx.seed_for("env", round_index, collector), options={"state": state})
        carry = ExplorerCarry(direction=1 - int(last["direction"]), episode=int(last["episode"]) + 1)
    else:
        env.reset(seed=c.seed if collector == 0 else ctx.seed_for("env", 0, collector))
        carry = ExplorerCarry()
    n = c.collector_steps(round_index, collector)
    if round_index == 0:
        policy = proximity = density = None
        candidates = None
        acted_with = -1
    else:
        acted_with = round_index - 1 if policy_round is None else policy_round
        policy = load_latest_policy(ctx, upto_round=acted_with)
        proximity = density = candidates = None
        if c.learner == "gcsl":  # (a ppo learner commands the task goal and needs no candidates)
            proximity = load_latest_proximity(ctx, upto_round=acted_with) if c.uses_labels else None
            density = load_latest_density(ctx, upto_round=acted_with) if c.uses_density else None
            buf = load_buffer(store, spec.state_dim, upto_round=acted_with, keep_demos=c.demos > 0)
            # sub-goal candidates: the states reached; a step that did not move (kept for the
            # policy's blocked-move term) would only count its state twice
            candidates = buf.next_states[remove_stationary(buf.states, buf.next_states)]
    demo, demo_metrics = None, {}
    if round_index == 0 and c.demos:
        demo, carry, demo_stats = demonstrate(env, c.demos, carry, max_steps=n, noise=c.demo_noise,
                                              rng=np.random.default_rng(ctx.seed_for("demo-noise", 0, collector)))
        n -= demo_stats.steps_taken
        demo_metrics = {"demo_trajectories": float(demo_stats.episodes), "demo_steps": float(demo_stats.steps_taken),
                        "demo_goals_reached": float(demo_stats.goals_reached)}
        if demo_stats.episodes < c.demos or n == 0:
            get_run_logger().warning(
                f"the {c.warmup_steps} warm-up steps ended the teleoperated demos after {demo_stats.episodes} of "
                f"{c.demos} trajectories (the last one possibly cut short); raise warmup_steps for all of them")
    base = c.steps_through_round(round_index - 1) if round_index > 0 else 0
    on_step = step_reporter(ctx.run_id, round_index, collector, base)
    done_before = c.collector_steps(round_index, collector) - n  # the demos' steps
    progress = (lambda k: on_step(done_before + k)) if on_step else None
    if policy is not None and c.learner == "ppo":  # the policy's own rollouts, every step stored
        out, carry, stats = rollout(env, n, policy, rng, carry, c.exploration.episode_length or spec.episode_length,
                                    on_step=progress)
    else:
        out, carry, stats = explore(env, n, c.subgoal_strategy, policy, proximity, density, c.density.threshold,
                                    candidates, c.exploration_for(spec.goal_when_reachable), rng, carry,
                                    on_step=progress)
    if demo is not None:
        out = {k: np.concatenate([demo[k], out[k]]) for k in out}
    seconds = time.perf_counter() - started
    store.write_record(record, {"stats": {k: int(v) for k, v in asdict(stats).items()}, "demo_metrics": demo_metrics, "seconds": seconds})
    crash_point("collect.before_shard")
    store.write_shard(key, shard_frame(store.run_id, key, out, spec.state_dim, policy_round=acted_with))
    crash_point("collect.after_shard")
    return {"shard": key, "rows": len(out["action"]), "skipped": False, "stats": stats, "demo_metrics": demo_metrics,
            "seconds": seconds}


def collection_metrics(results: list[dict]) -> dict[str, float]:
    """A round's collection metrics over all its collectors (counts added, then ratios);
    a collection skipped on resume counts with what it recorded."""
    done = [r for r in results if "stats" in r]
    stats = ExplorationStats.total([r["stats"] for r in done])
    metrics = stats.as_metrics() if stats.steps_taken else {}
    for r in done:
        for k, v in r["demo_metrics"].items():
            metrics[k] = metrics.get(k, 0.0) + v
    if done:
        metrics["time_collect_s"] = max(r["seconds"] for r in done)
    return metrics
