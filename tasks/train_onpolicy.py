"""Training of the RL baselines (``learner=ppo``): the PPO update of ``train_policy`` and
the ``train_classifier`` task (VICE's success classifier).

Round r's PPO update trains the policy of round r-1 (the one round r's ``collect``
acted with) on round r's shards, with rewards from the method's reward part computed
now: ``oracle_distance`` (FBRL) from the env, ``proximity`` (Human Preferences) from the
distance model trained on the labels harvested this round, ``classifier`` (VICE) from
this round's classifier. A reward model that does not exist yet (no label has arrived)
skips the update: the checkpoint is written as it was and the round goes on; nothing
waits for labels. Round 0 (the random warm start, no policy's rollouts) builds the
policy without updating it."""

from __future__ import annotations

import time

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from envs.goal_command import GoalCommandEnv
from gear_core.onpolicy import PPOGoalPolicy, Rollouts, minus_anchored_distance, ppo_update, segment_ends
from gear_core.vice import SuccessClassifier, train_classifier as fit_classifier
from infra.checkpoints import classifier_to_bytes, ppo_policy_to_bytes
from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.shards import ShardKey
from tasks.buffer import frame_states
from tasks.context import RunContext, configure_torch
from tasks.models import load_latest_classifier, load_latest_policy, load_latest_proximity
from tasks.records import record_name, recorded_metrics, write_metrics_record


def round_rollouts(ctx: RunContext, round_index: int, reward_fn) -> Rollouts:
    """The rollouts every collector wrote in round ``round_index``, collector after
    collector, with ``reward_fn(next_states, goals)``."""
    spec = ctx.spec
    frames = [ctx.store.read_shard(ShardKey(round_index, k)) for k in range(ctx.config.collectors)
              if ctx.store.has_shard(ShardKey(round_index, k))]
    if not frames:
        raise RuntimeError(f"round {round_index} of run {ctx.run_id} has no shard to train PPO on")
    states = np.concatenate([frame_states(df, "obs", spec.state_dim) for df in frames])
    next_states = np.concatenate([frame_states(df, "next_obs", spec.state_dim) for df in frames])
    goals = np.concatenate([frame_states(df, "goal", spec.state_dim) for df in frames])
    actions = np.concatenate([df["action"].to_numpy(np.int64) for df in frames])
    episodes = np.concatenate([df["episode"].to_numpy(np.int64) for df in frames])
    streams = np.concatenate([np.full(len(df), k) for k, df in enumerate(frames)])
    success = np.concatenate([df["is_success"].to_numpy(bool) for df in frames])
    ends, terminal = segment_ends(episodes, streams, success)
    rewards = np.asarray(reward_fn(next_states, goals), dtype=np.float64)
    return Rollouts(states, actions, next_states, goals, rewards, ends, terminal)


def reward_function(ctx: RunContext, round_index: int):
    """``f(next_states, goals)`` of the run's reward part, or None when its model does
    not exist yet."""
    kind = ctx.config.reward
    if kind == "oracle_distance":
        env = ctx.make_env()
        return lambda s, g: -env.oracle_distance(s, g)
    if kind == "proximity":
        model = load_latest_proximity(ctx, upto_round=round_index)
        return None if model is None else minus_anchored_distance(model.distance)
    if kind == "classifier":
        model = load_latest_classifier(ctx, upto_round=round_index)
        return None if model is None else model.log_success
    raise ValueError(f"method {ctx.config.method!r}: no reward {kind!r} for the ppo learner")


def train_ppo_policy(ctx: RunContext, round_index: int) -> dict:
    """The body of ``train_policy`` for ``learner=ppo`` (checkpoint not written yet)."""
    store, c = ctx.store, ctx.config
    key, record = store.checkpoint_key("policy", round_index), record_name("train_policy", round_index)
    started = time.perf_counter()
    configure_torch()
    spec = ctx.spec
    policy, ck = load_latest_policy(ctx, upto_round=round_index - 1, with_checkpoint=True, weights="trained")
    if policy is None:
        policy = PPOGoalPolicy(spec.low, spec.high, spec.n_actions, c.ppo, ctx.seed_for("policy-init", 0),
                               **spec.network_layout)
    if not isinstance(policy, PPOGoalPolicy):
        raise ValueError(f"run {ctx.run_id}: the policy checkpoint before round {round_index} is not a PPO policy")
    optimizer_state = ck.get("optimizer") if ck else None
    metrics: dict[str, float] = {"ppo_updated": 0.0}
    reward_fn = reward_function(ctx, round_index) if round_index > 0 else None
    if reward_fn is not None:
        data = round_rollouts(ctx, round_index, reward_fn)
        env = GoalCommandEnv(ctx.make_env(), c.exploration.episode_length or spec.episode_length)
        updated, optimizer_state = ppo_update(policy, optimizer_state, env, data, c.ppo,
                                              ctx.seed_for("ppo", round_index))
        metrics.update(updated)
        metrics["ppo_updated"] = 1.0
    metrics["time_train_policy_s"] = time.perf_counter() - started
    metrics = write_metrics_record(store, record, metrics)
    store.store.put_bytes(key, ppo_policy_to_bytes(policy, optimizer_state, c.env, ctx.seed_for("policy-init", 0)))
    crash_point("train_policy.after_checkpoint")
    return {"skipped": False, "metrics": metrics}


def visited_states(ctx: RunContext, round_index: int, most: int) -> tuple[np.ndarray, np.ndarray]:
    """(next states, their commanded goals) of the newest rounds up to ``round_index``,
    at most ``most`` rows: the newest (shards newest first, and of the oldest shard
    taken, its last rows)."""
    spec = ctx.spec
    keys = sorted((k for k in ctx.store.shards() if k.round <= round_index), reverse=True)
    states, goals, n = [], [], 0
    for k in keys:
        if n >= most:
            break
        df = ctx.store.read_shard(k)
        df = df.iloc[max(0, len(df) - (most - n)):]
        states.append(frame_states(df, "next_obs", spec.state_dim))
        goals.append(frame_states(df, "goal", spec.state_dim))
        n += len(df)
    if not states:
        return np.zeros((0, spec.state_dim)), np.zeros((0, spec.state_dim))
    return np.concatenate(states), np.concatenate(goals)


def goal_examples(ctx: RunContext) -> tuple[np.ndarray, np.ndarray]:
    """VICE's positives: ``classifier.goal_examples`` states in the success region of
    each of the two goals, the same set every round (seeded by the run)."""
    env = ctx.make_env()
    rng = np.random.default_rng(ctx.seed_for("goal-examples", 0))
    n = ctx.config.classifier.goal_examples
    examples = [env.sample_goal_examples(goal, n, rng) for goal in (env.forward_goal, env.backward_goal)]
    goals = [np.broadcast_to(goal, (n, len(goal))) for goal in (env.forward_goal, env.backward_goal)]
    return np.concatenate(examples), np.concatenate(goals)


@task(name="train_classifier", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def train_classifier(ctx: RunContext, round_index: int) -> dict:
    """VICE's success classifier, warm-started from the previous round's, trained on the
    goal examples against the states visited lately."""
    store, c = ctx.store, ctx.config
    key, record = store.checkpoint_key("classifier", round_index), record_name("train_classifier", round_index)
    if store.store.exists(key):
        return {"skipped": True, "metrics": recorded_metrics(store, record)}
    started = time.perf_counter()
    configure_torch()
    spec = ctx.spec
    model, ck = load_latest_classifier(ctx, upto_round=round_index - 1, with_checkpoint=True)
    if model is None:
        model = SuccessClassifier(spec.low, spec.high, c.classifier, ctx.seed_for("classifier-init", 0),
                                  **spec.network_layout)
    optimizer = torch.optim.Adam(model.parameters(), lr=c.classifier.lr)
    if ck is not None and ck.get("optimizer"):
        optimizer.load_state_dict(ck["optimizer"])
    positives, positive_goals = goal_examples(ctx)
    negatives, negative_goals = visited_states(ctx, round_index, c.classifier.negatives)
    torch.manual_seed(ctx.seed_for("classifier-torch", round_index))
    metrics = fit_classifier(model, optimizer, positives, positive_goals, negatives, negative_goals, c.classifier,
                             np.random.default_rng(ctx.seed_for("classifier", round_index)))
    metrics["time_train_classifier_s"] = time.perf_counter() - started
    metrics = write_metrics_record(store, record, metrics)
    store.store.put_bytes(key, classifier_to_bytes(model, optimizer, c.env, c.classifier,
                                                   ctx.seed_for("classifier-init", 0)))
    return {"skipped": False, "metrics": metrics}
