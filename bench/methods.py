"""Benchmark: gear, huge and gcsl on one env (Four Rooms by default), several seeds, one step budget.

    .venv/bin/python bench/methods.py --steps 20000 --seeds 0 1 2 --jobs 2
    .venv/bin/python bench/methods.py --env pusher --steps 30000 --seeds 0 1 2 --set demos=10 --set policy.demo_fraction=0.25
    .venv/bin/python bench/methods.py --env locobot --steps 60000 --seeds 0 1 --set policy.updates_per_round=600

A `gear sweep` (flows/sweep.py) of one env: every run a real `gear run` flow (Parquet
shards, MLflow through a local tracking server), ``--jobs`` at a time (Dask worker
processes, or threads with ``--task-runner threads``; one torch thread each), in the
data dir <out> (default bench/results/<env>_methods); invoking it again reads the
finished runs back instead of training them. Prints a markdown table of the final
success rate from rho_0 (sampled policy, the reported metric; and greedy), the mean
over the checkpoints after the first third of the run (stability), labels used and
wall time (the runs' rounds); the sweep's report (results.md/.csv/.json,
success_curves.png) is under <out>/sweeps/<name>/.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def methods_table(rows: list[dict], curves: dict, steps: int) -> str:
    """The benchmark's table, one line per method, from the sweep's rows and curves."""
    lines = ["| method | final success (mean) | per seed | best checkpoint (mean) | greedy final (mean) | "
             "greedy with memory final (mean) | mean over last 2/3 of checkpoints | labels | wall s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for method in dict.fromkeys(r["method"] for r in rows):
        runs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["seed"])
        late = [statistics.mean([v for s, v in curves[r["env"]][method][r["seed"]] if s >= steps / 3] or [float("nan")])
                for r in runs]
        mean = lambda key: statistics.mean(r.get(key, float("nan")) for r in runs)  # noqa: E731
        per_seed = ", ".join(f"{r['final_success']:.1f}" for r in runs)
        lines.append(f"| {method} | {mean('final_success'):.2f} | {per_seed} | {mean('best_success'):.2f} | "
                     f"{mean('final_greedy_success'):.2f} | {mean('final_memory_success'):.2f} | {statistics.mean(late):.2f} | {mean('labels'):.0f} | "
                     f"{mean('wall_s'):.0f} |")
    return "\n".join(lines)


def main() -> int:
    from flows.cli import _parse_overrides, set_quiet_defaults
    from flows.sweep import sweep_flow, sweep_tracking
    from flows.sweep_cli import make_sweep_task_runner

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="four_rooms")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=["gear", "huge", "gcsl"])
    parser.add_argument("--jobs", type=int, default=2, help="runs at once: Dask workers (or threads)")
    parser.add_argument("--task-runner", choices=("dask", "threads"), default="dask")
    parser.add_argument("--out", default=None, help="the sweep's data dir (default: bench/results/<env>_methods)")
    parser.add_argument("--name", default=None, help="the sweep's name (default: <env>-methods)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override passed to every run (as `gear run --set`)")
    args = parser.parse_args()
    set_quiet_defaults()
    os.environ.setdefault("GEAR_TORCH_THREADS", "1")
    out = str(Path(args.out or ROOT / f"bench/results/{args.env}_methods"))
    dask = args.task_runner == "dask"
    runner = make_sweep_task_runner(args.task_runner, None, args.jobs if dask else None, None if dask else args.jobs)
    with sweep_tracking(out, None) as uri:
        summary = sweep_flow.with_options(task_runner=runner)(
            envs=[args.env], methods=args.methods, seeds=args.seeds, steps=args.steps, data_dir=out,
            tracking_uri=uri, name=args.name or f"{args.env}-methods", overrides=_parse_overrides(args.set))
    print(f"\n{args.env}, {args.steps} env steps, oracle labels, seeds {args.seeds}, overrides {args.set}\n")
    print(methods_table(summary["rows"], summary["curves"], args.steps))
    print(f"\n{summary['ran']} runs trained, {summary['already_finished']} already finished; "
          f"report: {Path(summary['paths']['markdown']).parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
