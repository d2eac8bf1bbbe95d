"""Benchmark: gear, huge and gcsl on one env (Four Rooms by default), several seeds, one step budget.

    .venv/bin/python bench/methods.py --steps 20000 --seeds 0 1 2 --jobs 2
    .venv/bin/python bench/methods.py --env pusher --steps 30000 --seeds 0 1 2 --set demos=10 --set policy.demo_fraction=0.25
    .venv/bin/python bench/methods.py --env locobot --steps 60000 --seeds 0 1 --set policy.updates_per_round=600

Every run is a real `gear run` (Prefect flow, Parquet shards, MLflow), in its own
process and data dir, ``--jobs`` at a time (one torch thread each). Prints a markdown
table of the final success rate from rho_0 (sampled policy, the reported metric; and
greedy), the mean over all checkpoints after the first third of the run (stability),
labels used and wall time; writes the rows to <out>/results.json (default out:
bench/results/<env>_methods).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_run(env_name: str, method: str, seed: int, steps: int, out: Path, overrides: list[str]) -> dict:
    data_dir = out / f"{method}-s{seed}"
    env = dict(os.environ, GEAR_TORCH_THREADS="1", PREFECT_SERVER_ANALYTICS_ENABLED="false")
    t0 = time.time()
    proc = subprocess.run([str(ROOT / ".venv/bin/gear"), "run", "--env", env_name, "--method", method,
                           "--steps", str(steps), "--seed", str(seed), "--data-dir", str(data_dir),
                           "--run-id", f"bench-{method}-s{seed}", *[a for o in overrides for a in ("--set", o)]],
                          env=env, capture_output=True, text=True)
    wall = time.time() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{method} seed {seed} failed:\n{proc.stderr[-3000:]}")
    from infra.tracking import client_for, default_tracking_uri

    client = client_for(default_tracking_uri(str(data_dir)))
    run = client.search_runs([client.get_experiment_by_name(f"gear-{env_name}").experiment_id])[0]
    hist = sorted(client.get_metric_history(run.info.run_id, "eval_success_rate"), key=lambda m: m.step)
    greedy = sorted(client.get_metric_history(run.info.run_id, "eval_greedy_success_rate"), key=lambda m: m.step)
    late = [m.value for m in hist if m.step >= steps / 3]
    return {"method": method, "seed": seed, "final_success": hist[-1].value, "best_success": max(m.value for m in hist),
            "final_greedy": greedy[-1].value if greedy else float("nan"),
            "late_mean_success": statistics.mean(late) if late else float("nan"),
            "labels": int(run.data.metrics.get("labels_total", 0)), "wall_s": wall,
            "mlflow_run_id": run.info.run_id}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="four_rooms")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=["gear", "huge", "gcsl"])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=None, help="default: bench/results/<env>_methods")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override passed to every run (as `gear run --set`)")
    args = parser.parse_args()
    out = Path(args.out or ROOT / f"bench/results/{args.env}_methods")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(m, s) for m in args.methods for s in args.seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(lambda job: one_run(args.env, job[0], job[1], args.steps, out, args.set), jobs))
    for r in rows:
        print(json.dumps(r), flush=True)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    print(f"\n{args.env}, {args.steps} env steps, oracle labels, seeds {args.seeds}, overrides {args.set}\n")
    print("| method | final success (mean) | per seed | best checkpoint (mean) | greedy final (mean) | "
          "mean over last 2/3 of checkpoints | labels | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    for method in args.methods:
        r = [x for x in rows if x["method"] == method]
        mean = lambda key: statistics.mean(x[key] for x in r)  # noqa: E731
        per_seed = ", ".join(f"{x['final_success']:.1f}" for x in r)
        print(f"| {method} | {mean('final_success'):.2f} | {per_seed} | {mean('best_success'):.2f} | "
              f"{mean('final_greedy'):.2f} | {mean('late_mean_success'):.2f} | {mean('labels'):.0f} | {mean('wall_s'):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
