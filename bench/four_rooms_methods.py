"""Benchmark: gear, huge and gcsl on Four Rooms, several seeds, one step budget.

    .venv/bin/python bench/four_rooms_methods.py --steps 40000 --seeds 0 1 2

Every run goes through the real pipeline (Prefect flow, Parquet shards, MLflow) under
one temporary Prefect server. Prints a markdown table of the final success rate from
rho_0 (mean and per seed), the best checkpoint's, labels used and wall time, and
writes the rows to bench/results/four_rooms_methods.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=["gear", "huge", "gcsl"])
    parser.add_argument("--data-dir", default="bench/results/four_rooms-data")
    args = parser.parse_args()

    from flows.gear_flow import gear_run_flow
    from infra.tracking import client_for

    rows = []
    for method in args.methods:
        for seed in args.seeds:
            t0 = time.time()
            summary = gear_run_flow(env="four_rooms", method=method, steps=args.steps, seed=seed,
                                    data_dir=args.data_dir, run_id=f"bench-{method}-s{seed}-{int(t0)}")
            hist = client_for(summary["tracking_uri"]).get_metric_history(summary["mlflow_run_id"], "eval_success_rate")
            rows.append({"method": method, "seed": seed, "final_success": summary["final_success_rate"],
                         "best_success": max(m.value for m in hist), "labels": summary["labels_used"],
                         "wall_s": time.time() - t0, "mlflow_run_id": summary["mlflow_run_id"]})
            print(json.dumps(rows[-1]), flush=True)
    out = Path("bench/results")
    out.mkdir(parents=True, exist_ok=True)
    (out / "four_rooms_methods.json").write_text(json.dumps(rows, indent=2))
    print(f"\nFour Rooms, {args.steps} env steps, oracle labels, seeds {args.seeds}\n")
    print("| method | final success (mean) | per seed | best checkpoint (mean) | labels (mean) | wall s (mean) |")
    print("|---|---|---|---|---|---|")
    for method in args.methods:
        r = [x for x in rows if x["method"] == method]
        print(f"| {method} | {statistics.mean(x['final_success'] for x in r):.2f} | "
              f"{', '.join(f'{x['final_success']:.1f}' for x in r)} | {statistics.mean(x['best_success'] for x in r):.2f} | "
              f"{statistics.mean(x['labels'] for x in r):.0f} | {statistics.mean(x['wall_s'] for x in r):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
