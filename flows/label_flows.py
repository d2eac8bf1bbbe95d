"""Flows for crowd labels beside a running autonomous run.

* ``launch_label_batch``: cut comparisons from the run's latest shards and hand them to
  the run's labeller now (an MTurk HIT batch, or the web page's queue), outside the
  rhythm of the training rounds.
* ``harvest_labels_flow``: bring in whatever answers have arrived (on a schedule, every
  few minutes, in ``prefect.yaml``) and log label and cost statistics to the run's
  MLflow run, with the annotator and cost report (``labels/report.md``,
  ``labels/workers.csv``). The training flow also harvests once a round; both are idempotent.
"""

from __future__ import annotations

import json
import time

from prefect import flow

from flows.gear_flow import load_run_context
from infra.crowd_report import report_to_mlflow
from infra.tracking import log_bytes, log_metrics
from tasks.collect import steps_through_round
from tasks.labels import comparison_pairs, harvest_metrics, label_metrics, make_label_source, mturk_hit_ids


@flow(name="launch-label-batch")
def launch_label_batch(run_id: str, data_dir: str = "./gear-data", n_pairs: int = 96,
                       s3_endpoint_url: str | None = None) -> dict:
    """Queue ``n_pairs`` comparisons of the run's newest states with its labeller."""
    if n_pairs <= 0:
        raise ValueError(f"n_pairs must be a positive number of comparisons, got {n_pairs}")
    ctx = load_run_context(data_dir, run_id, s3_endpoint_url)
    shards = ctx.store.shard_rounds()
    if not shards:
        raise ValueError(f"run {run_id!r} has no trajectory shards yet: nothing to ask about")
    pairs = comparison_pairs(ctx, shards[-1], n_pairs)
    request_id = f"batch-{time.strftime('%Y%m%d-%H%M%S')}-{shards[-1]:06d}"
    pairs["pair_id"] = [f"{request_id}-{k:05d}" for k in range(len(pairs))]
    pairs["request_id"] = request_id
    make_label_source(ctx, shards[-1]).request(ctx.store, request_id, pairs)
    ctx.store.write_request(request_id, pairs)
    return {"request_id": request_id, "pairs": len(pairs), "labeler": ctx.config.labeler}


@flow(name="harvest-labels")
def harvest_labels_flow(run_id: str, data_dir: str = "./gear-data", s3_endpoint_url: str | None = None) -> dict:
    """Harvest once and log what the run's labels look like now."""
    ctx = load_run_context(data_dir, run_id, s3_endpoint_url)
    shards = ctx.store.shard_rounds()
    report = make_label_source(ctx, shards[-1] if shards else 0, for_request=False).harvest(ctx.store)
    metrics = label_metrics(ctx)
    metrics["harvest_new_labels"] = float(report.new_labels)
    metrics.update(harvest_metrics(report.accepted_assignments, report.rejected_assignments, report.spent_usd,
                                   ctx.config.labeler))
    step = steps_through_round(ctx, shards[-1]) if shards else 0
    log_metrics(ctx.mlflow, ctx.mlflow_run_id, metrics, step=step)
    if ctx.config.labeler == "mturk":
        log_bytes(ctx.mlflow, ctx.mlflow_run_id, json.dumps(mturk_hit_ids(ctx), indent=1).encode(),
                  "mturk", "hit_ids.json")
        report_to_mlflow(ctx.store, ctx.mlflow, ctx.mlflow_run_id)  # labels/report.md + labels/workers.csv
    return {"new_labels": report.new_labels, "accepted": report.accepted_assignments,
            "rejected": report.rejected_assignments, "spent_usd": report.spent_usd, "notes": report.notes[:20]}
