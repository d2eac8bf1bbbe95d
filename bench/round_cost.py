"""Benchmark: does a long run slow down as its buffer grows? Per-round wall time by stage
against the round index, read from a run's MLflow metrics.

    GEAR_TORCH_THREADS=1 .venv/bin/gear run --steps 300000 --seed 0 --data-dir /tmp/bench/roundcost --run-id roundcost-300k
    .venv/bin/python bench/round_cost.py --data-dir /tmp/bench/roundcost --run-id roundcost-300k [--bucket 25]

Every round logs the wall seconds of its tasks (``time_collect_s``, ``time_train_policy_s``,
``time_train_proximity_s``, ``time_train_density_s``, ``time_evaluate_s``) and of the round
in the flow (``time_round_s``), and the next round logs how long the flow's MLflow logging of the
previous round took (``time_tracking_prev_s``). Orchestration = round wall minus the
critical path of its tasks (collect, then the longest training task, then evaluation).
Prints the median of each per bucket of ``--bucket`` rounds, and the slope of a
least-squares line through the round wall time against the round index (seconds per 100
rounds), so that growth shows as a number.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ("time_collect_s", "time_train_policy_s", "time_train_proximity_s", "time_train_density_s",
          "time_evaluate_s", "time_tracking_prev_s", "time_round_s")


def per_round(tracking_uri: str, mlflow_run_id: str) -> dict[int, dict[str, float]]:
    from infra.tracking import client_for

    client = client_for(tracking_uri)
    rounds = {m.step: int(m.value) for m in client.get_metric_history(mlflow_run_id, "round")}
    rows: dict[int, dict[str, float]] = {r: {} for r in rounds.values()}
    for key in STAGES + ("buffer_rows", "labels_total"):
        for m in client.get_metric_history(mlflow_run_id, key):
            rows[rounds[m.step]][key] = m.value
    for row in rows.values():
        train = max(row.get(k, 0.0) for k in ("time_train_policy_s", "time_train_proximity_s", "time_train_density_s"))
        critical = row.get("time_collect_s", 0.0) + train + row.get("time_evaluate_s", 0.0)
        row["orchestration_s"] = row.get("time_round_s", 0.0) - critical
    return rows


def main() -> int:
    from flows.gear_flow import load_run_context

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", required=True)
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--bucket", type=int, default=25)
    args = parser.parse_args()
    ctx = load_run_context(args.data_dir, args.run_id)
    rows = per_round(ctx.tracking_uri, ctx.mlflow_run_id)
    done = sorted(r for r in rows if "time_round_s" in rows[r] and r > 0)
    cols = ("time_collect_s", "time_train_policy_s", "time_train_proximity_s", "time_train_density_s",
            "time_evaluate_s", "orchestration_s", "time_tracking_prev_s", "time_round_s")
    print(f"run {args.run_id}: rounds 1..{done[-1]} ({int(ctx.config.steps_through_round(done[-1]))} env steps), "
          f"median seconds per round in buckets of {args.bucket} rounds\n")
    print("| rounds | buffer rows | labels | collect | train policy | train proximity | train density | "
          "evaluate (when run) | orchestration | tracking + state | round |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for start in range(1, done[-1] + 1, args.bucket):
        chunk = [rows[r] for r in done if start <= r < start + args.bucket]
        if not chunk:
            continue

        def med(key):
            vals = [row[key] for row in chunk if key in row]
            return f"{statistics.median(vals):.2f}" if vals else "-"

        print(f"| {start}-{start + len(chunk) - 1} | {chunk[-1].get('buffer_rows', 0):.0f} | "
              f"{chunk[-1].get('labels_total', 0):.0f} | " + " | ".join(med(c) for c in cols) + " |")
    x = np.array(done, dtype=float)
    for key in ("time_round_s", "time_collect_s", "time_train_policy_s", "time_train_proximity_s",
                "time_train_density_s", "orchestration_s"):
        y = np.array([rows[r].get(key, np.nan) for r in done])
        ok = ~np.isnan(y)
        if ok.sum() > 2:
            slope = np.polyfit(x[ok], y[ok], 1)[0]
            print(f"slope of {key}: {100 * slope:+.3f} s per 100 rounds (median {np.median(y[ok]):.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
