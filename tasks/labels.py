"""Label tasks: ``label_request`` queues comparisons, ``harvest_labels`` brings in
whatever answers have arrived. Neither waits for a person."""

from __future__ import annotations

import numpy as np
import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.label_sources import HarvestReport, LabelSource, OracleConfig, OracleLabelSource
from tasks.buffer import frame_states
from tasks.context import RunContext
from tasks.records import record_name

RECENT_SHARDS = 5  # rounds


def make_label_source(ctx: RunContext, round_index: int, for_request: bool = True) -> LabelSource:
    """The configured source: oracle (here), web page or MTurk HITs (infra). A web or
    MTurk source built only to harvest gets no env (it renders nothing)."""
    c = ctx.config
    if c.labeler == "oracle":
        env = ctx.make_env()
        rng = np.random.default_rng(ctx.seed_for("oracle", round_index))
        return OracleLabelSource(env.oracle_distance, OracleConfig(noise=c.oracle_noise), rng)
    env = ctx.make_env() if for_request else None
    if c.labeler == "web":
        from infra.label_web import WebLabelSource

        return WebLabelSource(env)
    if c.labeler == "mturk":
        from infra.mturk_client import mturk_source_from_environment

        return mturk_source_from_environment(ctx.store, env, ctx.config)
    raise ValueError(f"unknown labeler {c.labeler!r}; accepted: oracle, web, mturk")


def comparison_pairs(ctx: RunContext, round_index: int, n_pairs: int) -> pd.DataFrame:
    """``n_pairs`` pairs of states from the shards of the most recent rounds (every
    collector's), each with a goal: the forward and the backward goal in turn (one
    proximity model serves both)."""
    store = ctx.store
    env = ctx.make_env()
    d = env.spec_.state_dim
    keys = store.shards()
    recent = set(sorted({k.round for k in keys if k.round <= round_index})[-RECENT_SHARDS:])
    keys = [k for k in keys if k.round in recent]
    states = np.concatenate([frame_states(store.read_shard(k), "next_obs", d) for k in keys]) if keys else np.zeros((0, d))
    if len(states) < 2 or n_pairs == 0:
        return pd.DataFrame(columns=["pair_id", "s_i", "s_j", "goal", "request_id"])
    rng = np.random.default_rng(ctx.seed_for("pairs", round_index))
    i = rng.integers(0, len(states), n_pairs)
    j = (i + rng.integers(1, len(states), n_pairs)) % len(states)
    goals = np.where((np.arange(n_pairs) % 2 == 0)[:, None], env.forward_goal, env.backward_goal)
    request_id = f"round-{round_index:06d}"
    return pd.DataFrame({
        "pair_id": [f"{request_id}-{k:05d}" for k in range(n_pairs)],
        "s_i": list(states[i]), "s_j": list(states[j]), "goal": list(goals),
        "request_id": request_id,
    })


@task(name="label_request", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1,
      retry_condition_fn=never_retry_corruption)
def label_request(ctx: RunContext, round_index: int) -> dict:
    """Queues this round's comparisons with the label source. Idempotent per round."""
    c = ctx.config
    store = ctx.store
    request_id = f"round-{round_index:06d}"
    if not c.uses_labels or c.labels_per_round == 0:
        return {"requested": 0, "skipped": True}
    if request_id in store.request_ids():
        return {"requested": 0, "skipped": True}
    n = c.labels_per_round
    if c.max_labels:  # only a capped run needs the count of what it asked so far
        already = sum(len(store.read_request(r)) for r in store.request_ids())
        n = max(0, min(n, c.max_labels - already))
    if n == 0:
        return {"requested": 0, "skipped": True}
    pairs = comparison_pairs(ctx, round_index, n)
    if pairs.empty:
        return {"requested": 0, "skipped": True}
    source = make_label_source(ctx, round_index)
    source.request(store, request_id, pairs)
    crash_point("label_request.before_record")
    # the request is recorded last: a crash before this line makes the retry ask again,
    # and label ids (per pair) keep answers from being counted twice
    store.write_request(request_id, pairs)
    return {"requested": len(pairs), "skipped": False}


@task(name="harvest_labels", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=2,
      retry_condition_fn=never_retry_corruption)
def harvest_labels(ctx: RunContext, round_index: int) -> dict:
    """Brings in answers that arrived since the last harvest (none to wait for).

    Exactly once per round: the harvest records how many labels the run holds when it
    is done, and the round's new labels are the growth since the previous round's
    harvest, so a harvest cut short by a crash and run again still counts every label
    that came in (the labels themselves are deduplicated by id); a finished harvest is
    not run again."""
    if not ctx.config.uses_labels:
        return {"new_labels": 0}
    store = ctx.store
    done = store.read_record(record_name("harvest_labels", round_index))
    if done is not None:
        return done
    report: HarvestReport = make_label_source(ctx, round_index, for_request=False).harvest(store)
    crash_point("harvest_labels.before_record")
    held = int(len(store.known_label_ids()))
    before = store.read_record(record_name("harvest_labels", round_index - 1)) if round_index > 0 else {"labels_held": 0}
    out = {
        "new_labels": held - int(before["labels_held"]) if before and "labels_held" in before else int(report.new_labels),
        "labels_held": held,
        "annotators": sorted(report.annotators),
        "accepted_assignments": int(report.accepted_assignments),
        "rejected_assignments": int(report.rejected_assignments),
        "spent_usd": float(report.spent_usd),
    }
    store.write_record(record_name("harvest_labels", round_index), out)
    return out


def label_metrics(ctx: RunContext) -> dict[str, float]:
    """Labels by source, distinct annotators: logged per round."""
    labels = ctx.store.read_labels()
    out = {"labels_total": float(len(labels)), "annotators_distinct": float(labels["annotator"].nunique()) if len(labels) else 0.0}
    for source, n in labels["source"].value_counts().items() if len(labels) else []:
        out[f"labels_{source}"] = float(n)
    return out


def harvest_metrics(accepted: int, rejected: int, spent_usd: float, labeler: str) -> dict[str, float]:
    """What a harvest says about the crowd: acceptance rate (when any assignment was
    decided) and, for MTurk, the money spent so far."""
    out: dict[str, float] = {}
    if accepted + rejected:
        out["harvest_acceptance_rate"] = accepted / (accepted + rejected)
    if labeler == "mturk":
        out["mturk_spent_usd"] = float(spent_usd)
    return out


def mturk_hit_ids(ctx: RunContext) -> list[str]:
    """HIT ids the run has created (read from the MTurk records in its store)."""
    from infra.mturk_client import MTurkRequester

    return sorted(h["hit_id"] for h in MTurkRequester.created_hits(ctx.store) if h.get("hit_id"))
