"""Label tasks: ``label_request`` queues comparisons, ``harvest_labels`` brings in
whatever answers have arrived. Neither waits for a person."""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from gear_core.queries import random_pairs, ranked_pairs
from infra.corruption import CorruptFileError, never_retry_corruption
from infra.crash_points import crash_point
from infra.label_sources import HarvestReport, LabelSource, OracleConfig, OracleLabelSource, RequestRefused
from tasks.buffer import frame_states
from tasks.context import RunContext, configure_torch
from tasks.models import load_latest_proximity
from tasks.records import record_name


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
    """``n_pairs`` pairs of states from the shards of the last ``label_pool_rounds`` rounds
    (every collector's; 0: every round so far), each with a goal: the forward and the
    backward goal in turn (one proximity model serves both). Which pairs:
    ``label_queries`` (gear_core/queries.py); ``ranked`` draws uniformly until a proximity
    model exists."""
    store = ctx.store
    env = ctx.make_env()
    d = env.spec_.state_dim
    keys = store.shards()
    rounds = sorted({k.round for k in keys if k.round <= round_index})
    recent = set(rounds[-ctx.config.label_pool_rounds:] if ctx.config.label_pool_rounds else rounds)
    keys = [k for k in keys if k.round in recent]
    states = np.concatenate([frame_states(store.read_shard(k), "next_obs", d) for k in keys]) if keys else np.zeros((0, d))
    if len(states) < 2 or n_pairs == 0:
        return pd.DataFrame(columns=["pair_id", "s_i", "s_j", "goal", "request_id"])
    rng = np.random.default_rng(ctx.seed_for("pairs", round_index))
    forward = np.arange(n_pairs) % 2 == 0
    goals = np.where(forward[:, None], env.forward_goal, env.backward_goal)
    ranked = ctx.config.queries(ctx.spec.label_queries) == "ranked"
    model = load_latest_proximity(ctx, upto_round=round_index - 1) if ranked else None
    if model is None:
        i, j = random_pairs(len(states), n_pairs, rng)
    else:
        configure_torch()
        i, j = np.zeros(n_pairs, dtype=np.int64), np.zeros(n_pairs, dtype=np.int64)
        for goal, rows in ((env.forward_goal, forward), (env.backward_goal, ~forward)):
            i[rows], j[rows] = ranked_pairs(model.distance(states, goal), int(rows.sum()),
                                            ctx.config.label_top_fraction, rng)
    request_id = f"round-{round_index:06d}"
    return pd.DataFrame({
        "pair_id": [f"{request_id}-{k:05d}" for k in range(n_pairs)],
        "s_i": list(states[i]), "s_j": list(states[j]), "goal": list(goals),
        "request_id": request_id,
    })


REQUEST_ATTEMPTS = 5  # a failing request is asked at rounds r, r+1, r+3, r+7, r+15, then given up


def retry_round(failed_at: int, failures: int) -> int:
    """The round of the next try after ``failures`` failures in a row, the last at round
    ``failed_at``: 1, 2, 4, 8 ... rounds later (a request first tried at round r is tried
    again at r+1, r+3, r+7, r+15)."""
    return failed_at + 2 ** (failures - 1)


def trouble_reason(exc: BaseException) -> str:
    """One line naming what went wrong: the exception's type and message, cut short."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}"[:300]


def _log():
    from prefect.exceptions import MissingContextError

    try:
        return get_run_logger()
    except MissingContextError:  # called as task.fn() outside a flow
        return logging.getLogger(__name__)


def _previous(store, task_name: str, round_index: int) -> dict:
    """The previous round's record of a label task ({} before the first or for a run
    stored before label trouble was recorded)."""
    return (store.read_record(record_name(task_name, round_index - 1)) or {}) if round_index > 0 else {}


def _own_pairs(ctx: RunContext, round_index: int, request_id: str, requested: set[str], pending: dict) -> pd.DataFrame:
    """This round's comparisons: the stored ones when a try of this round failed before
    a crash, else new pairs (within the round's count, ``RunConfig.labels_in_round``, and
    the run's ``max_labels``)."""
    c, store = ctx.config, ctx.store
    n, cap = c.labels_in_round(round_index, ctx.spec.labels_per_round), c.label_cap(ctx.spec.label_budget)
    if not n:  # a run that asks none
        return pd.DataFrame()
    if store.has_unasked(request_id):
        return store.read_unasked(request_id)
    if cap:  # only a capped run needs the count of what it asked so far (pending retries included)
        already = sum(len(store.read_request(r)) for r in requested) + sum(p["pairs"] for p in pending.values())
        n = max(0, min(n, cap - already))
    return comparison_pairs(ctx, round_index, n) if n else pd.DataFrame()


@task(name="label_request", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1,
      retry_condition_fn=never_retry_corruption)
def label_request(ctx: RunContext, round_index: int) -> dict:
    """Queues this round's comparisons with the label source, and asks again the earlier
    requests that failed and are due. Crowd trouble never stops the round:

    * a request that raises (an outage, throttling, a refused value, a Question too large)
      is logged with its reason, counted in ``errors`` (MLflow: ``label_errors``), its
      pairs kept (``RunStore.write_unasked``) and tried again with backoff (``retry_round``:
      rounds r+1, r+3, r+7, r+15), given up after ``REQUEST_ATTEMPTS`` tries;
    * a request the source refuses (``RequestRefused``: MTurk's budget cap) is recorded as
      refused, not as requested (``store.request_ids()`` does not list it), and not retried;
    * a request taken is recorded (``store.write_request``) last, so a crash before makes
      the retry ask again (label ids keep answers from being counted twice).

    Idempotent per round: the outcome of every request tried, what is still pending and
    the run's totals so far are the round's record, returned as is once written."""
    c, store = ctx.config, ctx.store
    if not c.uses_labels:
        return {"requested": 0, "skipped": True}
    name = record_name("label_request", round_index)
    done = store.read_record(name)
    if done is not None:
        return done
    prev = _previous(store, "label_request", round_index)
    pending: dict[str, dict] = dict(prev.get("pending", {}))
    requested = set(store.request_ids())
    asks: list[tuple[str, pd.DataFrame]] = []
    for rid, state in sorted(pending.items()):
        if state["next_round"] <= round_index:
            asks.append((rid, store.read_unasked(rid)))
    request_id = f"round-{round_index:06d}"
    if request_id in requested:  # asked by a try of this round that crashed before its record
        pairs = store.read_request(request_id)
    else:
        pairs = _own_pairs(ctx, round_index, request_id, requested, pending)
    own_asked = not pairs.empty
    if own_asked:
        asks.append((request_id, pairs))
    outcomes: dict[str, dict] = {}
    errors = refused = 0
    source, source_error = None, None
    if any(rid not in requested for rid, _ in asks):
        try:
            source = make_label_source(ctx, round_index)
        except CorruptFileError:
            raise
        except Exception as exc:  # e.g. MTurk settings refused: every ask of this round fails with it
            source_error = exc
    for rid, pairs in asks:
        state = pending.get(rid, {"round": round_index, "attempts": 0})
        attempt = int(state["attempts"]) + 1
        if rid in requested:  # taken by a try of this round that crashed before its record
            pending.pop(rid, None)
            outcomes[rid] = {"status": "requested", "pairs": len(pairs), "attempt": attempt}
            continue
        try:
            if source_error is not None:
                raise source_error
            source.request(store, rid, pairs)
        except CorruptFileError:
            raise
        except RequestRefused as exc:
            refused += 1
            if not store.has_unasked(rid):
                store.write_unasked(rid, pairs)
            pending.pop(rid, None)
            outcomes[rid] = {"status": "refused", "pairs": len(pairs), "attempt": attempt,
                             "reason": trouble_reason(exc)}
            _log().warning("label request %s (%d pairs) refused, not asked: %s", rid, len(pairs), trouble_reason(exc))
            continue
        except Exception as exc:  # crowd trouble: recorded, retried later, never raised
            errors += 1
            reason = trouble_reason(exc)
            if not store.has_unasked(rid):
                store.write_unasked(rid, pairs)
            if attempt >= REQUEST_ATTEMPTS:
                pending.pop(rid, None)
                outcomes[rid] = {"status": "abandoned", "pairs": len(pairs), "attempt": attempt, "reason": reason}
                _log().warning("label request %s failed (try %d of %d, given up): %s", rid, attempt,
                               REQUEST_ATTEMPTS, reason)
            else:
                retry = retry_round(round_index, attempt)
                pending[rid] = {"round": state["round"], "attempts": attempt, "next_round": retry, "reason": reason,
                                "pairs": len(pairs)}
                outcomes[rid] = {"status": "failed", "pairs": len(pairs), "attempt": attempt, "reason": reason,
                                 "next_round": retry}
                _log().warning("label request %s failed (try %d of %d), tried again at round %d: %s", rid, attempt,
                               REQUEST_ATTEMPTS, retry, reason)
            continue
        if rid == request_id:
            crash_point("label_request.before_record")
        store.write_request(rid, pairs)
        pending.pop(rid, None)
        outcomes[rid] = {"status": "requested", "pairs": len(pairs), "attempt": attempt}
    taken = [o["pairs"] for o in outcomes.values() if o["status"] == "requested"]
    out = {
        "requested": int(sum(taken)), "skipped": not own_asked, "outcomes": outcomes, "pending": pending,
        "errors": errors, "refused": refused,
        "errors_total": int(prev.get("errors_total", 0)) + errors,
        "refused_total": int(prev.get("refused_total", 0)) + refused,
    }
    store.write_record(name, out)
    return out


@task(name="harvest_labels", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=2,
      retry_condition_fn=never_retry_corruption)
def harvest_labels(ctx: RunContext, round_index: int) -> dict:
    """Brings in answers that arrived since the last harvest (none to wait for).

    Exactly once per round: the harvest records how many labels the run holds when it
    is done, and the round's new labels are the growth since the previous round's
    harvest, so a harvest cut short by a crash and run again still counts every label
    that came in (the labels themselves are deduplicated by id); a finished harvest is
    not run again.

    A harvest that raises (an outage, throttling) is logged with its reason, counted in
    ``errors`` (MLflow: ``label_errors``) and the round goes on with the labels it has;
    after k failures in a row the next harvest is ``retry_round`` away (1, 2, 4 ...
    rounds), rounds in between skip it (``deferred``)."""
    if not ctx.config.uses_labels:
        return {"new_labels": 0}
    store = ctx.store
    done = store.read_record(record_name("harvest_labels", round_index))
    if done is not None:
        return done
    prev = _previous(store, "harvest_labels", round_index)
    failures, next_round = int(prev.get("failures", 0)), int(prev.get("next_round", 0))
    report, error, deferred = HarvestReport(source=ctx.config.labeler), None, round_index < next_round
    if not deferred:
        try:
            report = make_label_source(ctx, round_index, for_request=False).harvest(store)
            failures, next_round = 0, 0
        except CorruptFileError:
            raise
        except Exception as exc:  # crowd trouble: recorded, tried again later, never raised
            error = trouble_reason(exc)
            failures += 1
            next_round = retry_round(round_index, failures)
            _log().warning("harvest of round %d failed (%d in a row), tried again at round %d: %s", round_index,
                           failures, next_round, error)
    crash_point("harvest_labels.before_record")
    held = int(len(store.known_label_ids()))
    before = prev if round_index > 0 else {"labels_held": 0}
    out = {
        "new_labels": held - int(before["labels_held"]) if "labels_held" in before else int(report.new_labels),
        "labels_held": held,
        "annotators": sorted(report.annotators),
        "accepted_assignments": int(report.accepted_assignments),
        "rejected_assignments": int(report.rejected_assignments),
        "spent_usd": float(report.spent_usd),
        "errors": int(error is not None),
        "errors_total": int(prev.get("errors_total", 0)) + int(error is not None),
        "failures": failures, "next_round": next_round, "deferred": deferred,
    }
    if error is not None:
        out["error"] = error
    if error is not None or deferred:  # no fresh harvest: the money spent stays what the last one said
        out["spent_usd"] = float(prev.get("spent_usd", 0.0))
    store.write_record(record_name("harvest_labels", round_index), out)
    return out


def label_trouble_metrics(requested: dict, harvested: dict) -> dict[str, float]:
    """The run's label trouble so far, logged per round: ``label_errors`` (requests and
    harvests that raised) and ``label_requests_refused`` (batches the source refused,
    e.g. for the budget)."""
    return {"label_errors": float(requested.get("errors_total", 0) + harvested.get("errors_total", 0)),
            "label_requests_refused": float(requested.get("refused_total", 0))}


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


def check_label_settings(labeler: str, environ=None) -> None:
    """Reads the settings a labeller takes from the environment (MTurk: ``GEAR_MTURK_*``)
    so that a bad value stops the run at start-up, before any work, with a message
    naming the variable, its value and what is accepted. Nothing to read for the others."""
    if labeler == "mturk":
        from infra.mturk_client import mturk_config_from_environment

        mturk_config_from_environment(environ)
