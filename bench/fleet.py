"""Benchmark: one learner, many collectors, on Dask through Prefect.

    .venv/bin/python bench/fleet.py throughput [--tasks 8] [--steps-per-task 4000] [--repeats 3]
    .venv/bin/python bench/fleet.py end-to-end [--steps 30000] [--seed 0] [--variants 0 3 4]
    .venv/bin/python bench/fleet.py overlap [--steps 30000] [--seed 0] [--variants ...]

``throughput``: the collect stage alone. A short GEAR run on Four Rooms provides real
checkpoints (policy, proximity, density after 5 rounds); then ``--tasks`` collect tasks
of ``--steps-per-task`` steps each (the GEAR policy acting) are run as one Prefect flow
on a Dask cluster of 1 and of 2 worker processes (started once and warmed up before
timing, one torch thread each). Each trial collects into a fresh copy of the prepared
run. Throughput = env steps of the stage / wall time of the stage (submission to the
last result); parallel efficiency = throughput(2 workers) / (2 x throughput(1 worker)).
Median of ``--repeats`` trials.

``end-to-end``: `gear run` on Four Rooms with 1 collector (threads), 1 collector (Dask)
and 2 collectors (Dask, 2 workers) at the same total env-step budget, evaluated every
2,000 env steps: 2 collectors of 1,000 steps a round (half the rounds, so half the policy
updates per env step), and 2 collectors of 500 steps a round (the 1-collector run's rounds
and updates, the collection shared), with and without ``collect_ahead``. Reports the wall time to the first checkpoint at >= 0.9 success from
rho_0, the wall time at the end, and the learner's share of the wall time (the training
tasks' critical path over the round wall time, summed over rounds).

``overlap``: `gear run` with and without ``collect_ahead`` (collection of round r+1
beside round r's training), 1 collector, threads and Dask: the same figures.

Every number is printed as a markdown table; the runs' rows go to
bench/results/fleet/<part>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench/results/fleet"


# ---- the collect stage --------------------------------------------------------------------

def prepare_run(folder: Path) -> tuple[str, str]:
    """A GEAR run of 6 rounds on Four Rooms (real checkpoints to act with)."""
    subprocess.run([str(ROOT / ".venv/bin/gear"), "run", "--steps", "6000", "--seed", "0", "--data-dir", str(folder),
                    "--run-id", "prepared"], check=True, capture_output=True, env=dict(os.environ, GEAR_TORCH_THREADS="2"))
    return str(folder), "prepared"


def collect_stage(data_dir: str, run_id: str, tasks: int, steps_per_task: int, address: str) -> float:
    """Seconds of wall for ``tasks`` collect tasks of round 6 (acting with round 5's
    checkpoints), submitted at once to the Dask cluster at ``address``."""
    from prefect import flow
    from prefect_dask import DaskTaskRunner

    from flows.gear_flow import load_run_context
    from tasks.collect import collect

    r = 6
    ctx = load_run_context(data_dir, run_id)
    # a config under which each of ``tasks`` collectors takes ``steps_per_task`` steps in round 6
    ctx = replace(ctx, config=replace(ctx.config, collectors=tasks, round_steps=steps_per_task, warmup_steps=0,
                                      steps=r * tasks * steps_per_task))

    @flow(name="collect-stage-benchmark", task_runner=DaskTaskRunner(address=address))
    def stage() -> float:
        t0 = time.perf_counter()
        futures = [collect.submit(ctx, r, k, r - 1) for k in range(tasks)]
        rows = sum(f.result()["rows"] for f in futures)
        assert rows > 0
        return time.perf_counter() - t0

    return stage()


def throughput(args) -> list[dict]:
    from distributed import LocalCluster

    work = Path(tempfile.mkdtemp(prefix="gear-fleet-"))
    data_dir, run_id = (args.prepared, "prepared") if args.prepared else prepare_run(work / "prepared")
    rows = []
    os.environ["GEAR_TORCH_THREADS"] = "1"
    for workers in (1, 2):
        print(f"starting a LocalCluster of {workers} worker(s)", flush=True)
        with LocalCluster(n_workers=workers, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
            times = []
            for trial in range(args.repeats + 1):  # trial 0 warms the workers up (imports, first model load)
                copy = work / f"w{workers}-t{trial}"
                shutil.copytree(data_dir, copy)
                times.append(collect_stage(str(copy), run_id, args.tasks, args.steps_per_task, cluster.scheduler_address))
                shutil.rmtree(copy)
            wall = statistics.median(times[1:])
            rows.append({"workers": workers, "tasks": args.tasks, "steps_per_task": args.steps_per_task,
                         "stage_wall_s": wall, "trials_s": times[1:], "warmup_s": times[0],
                         "steps_per_s": args.tasks * args.steps_per_task / wall})
    shutil.rmtree(work, ignore_errors=True)
    eff = rows[1]["steps_per_s"] / (2 * rows[0]["steps_per_s"])
    print(f"\ncollect stage, {args.tasks} tasks x {args.steps_per_task} env steps (GEAR policy acting), "
          f"median of {args.repeats}\n")
    print("| Dask workers | stage wall s | env steps / s | trials s |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['workers']} | {r['stage_wall_s']:.2f} | {r['steps_per_s']:.0f} | "
              f"{', '.join(f'{t:.2f}' for t in r['trials_s'])} |")
    print(f"\nparallel efficiency (2 workers): {eff:.2f}")
    return rows + [{"parallel_efficiency": eff}]


# ---- whole runs ------------------------------------------------------------------------------

def gear_run(folder: Path, steps: int, seed: int, args: list[str]) -> dict:
    """One `gear run` on Four Rooms; returns its timing figures read back from MLflow."""
    from infra.tracking import client_for, default_tracking_uri

    t0 = time.time()
    subprocess.run([str(ROOT / ".venv/bin/gear"), "run", "--steps", str(steps), "--seed", str(seed),
                    "--data-dir", str(folder), "--run-id", "bench", *args], check=True, capture_output=True,
                   env=dict(os.environ, GEAR_TORCH_THREADS=os.environ.get("GEAR_TORCH_THREADS", "1")))
    process_wall = time.time() - t0
    client = client_for(default_tracking_uri(str(folder)))
    run = client.search_runs([client.get_experiment_by_name("gear-four_rooms").experiment_id])[0]

    def history(key):
        return {m.step: m.value for m in client.get_metric_history(run.info.run_id, key)}

    success, wall = history("eval_success_rate"), history("wall_seconds")
    rounds = history("time_round_s")
    learner = sum(max(history(k).get(s, 0.0) for k in ("time_train_policy_s", "time_train_proximity_s",
                                                       "time_train_density_s")) for s in rounds)
    reached = [s for s in sorted(success) if success[s] >= 0.9]
    return {"args": " ".join(args), "process_wall_s": process_wall, "flow_wall_s": max(wall.values()),
            "steps_to_90": reached[0] if reached else None, "wall_to_90_s": wall[reached[0]] if reached else None,
            "final_success": success[max(success)], "success": [success[s] for s in sorted(success)],
            "learner_share": learner / sum(rounds.values())}


def compare_runs(variants: list[tuple[str, list[str]]], steps: int, seed: int, only: list[int] | None = None) -> list[dict]:
    if only:
        bad = [i for i in only if not 0 <= i < len(variants)]
        if bad:
            raise SystemExit(f"--variants {bad}: there are {len(variants)} variants, 0 to {len(variants) - 1}: "
                             + "; ".join(f"{i} {name}" for i, (name, _) in enumerate(variants)))
        variants = [variants[i] for i in only]
    rows = []
    for name, extra in variants:
        folder = Path(tempfile.mkdtemp(prefix="gear-fleet-run-"))
        row = gear_run(folder, steps, seed, extra) | {"variant": name}
        rows.append(row)
        print(json.dumps(row), flush=True)
        shutil.rmtree(folder, ignore_errors=True)
    print(f"\nFour Rooms, GEAR, oracle labels, {steps} env steps, seed {seed}, evaluated every 2,000 env steps\n")
    print("| variant | wall to 0.9 success s | env steps to 0.9 | wall at the end s | final success | "
          "learner share of wall | success per checkpoint |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        w90 = f"{r['wall_to_90_s']:.0f}" if r["wall_to_90_s"] is not None else "not reached"
        print(f"| {r['variant']} | {w90} | {r['steps_to_90'] or '-'} | {r['flow_wall_s']:.0f} | {r['final_success']:.1f} | "
              f"{r['learner_share']:.2f} | {' '.join(f'{v:.1f}' for v in r['success'])} |")
    return rows


# two collectors sharing the 1-collector run's rounds (1,000 env steps and 300 policy updates
# each): the same update-to-data ratio
HALF_ROUNDS = ["--collectors", "2", "--task-runner", "dask", "--dask-workers", "2", "--set", "round_steps=500",
               "--set", "warmup_steps=500", "--set", "eval_every_rounds=2"]


def end_to_end(args) -> list[dict]:
    return compare_runs([
        ("1 collector, threads", ["--set", "eval_every_rounds=2"]),
        ("1 collector, Dask (2 workers)", ["--task-runner", "dask", "--dask-workers", "2", "--set", "eval_every_rounds=2"]),
        ("2 collectors, Dask (2 workers)", ["--collectors", "2", "--task-runner", "dask", "--dask-workers", "2",
                                            "--set", "eval_every_rounds=1"]),
        ("2 collectors of 500 steps a round, Dask (2 workers)", HALF_ROUNDS),
        ("2 collectors of 500 steps a round, collect_ahead, Dask (2 workers)",
         [*HALF_ROUNDS, "--set", "collect_ahead=true"]),
    ], args.steps, args.seed, args.variants)



def overlap(args) -> list[dict]:
    return compare_runs([
        ("threads, collect_ahead off", ["--set", "eval_every_rounds=2"]),
        ("threads, collect_ahead on", ["--set", "eval_every_rounds=2", "--set", "collect_ahead=true"]),
        ("Dask (2 workers), collect_ahead off", ["--task-runner", "dask", "--dask-workers", "2", "--set", "eval_every_rounds=2"]),
        ("Dask (2 workers), collect_ahead on", ["--task-runner", "dask", "--dask-workers", "2", "--set", "eval_every_rounds=2",
                                                "--set", "collect_ahead=true"]),
    ], args.steps, args.seed, args.variants)


def main() -> int:
    from flows.cli import set_quiet_defaults

    set_quiet_defaults()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="part", required=True)
    p = sub.add_parser("throughput")
    p.add_argument("--tasks", type=int, default=8)
    p.add_argument("--steps-per-task", type=int, default=4000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--prepared", default=None, help="data dir of a prepared run (run id 'prepared') to reuse")
    for name in ("end-to-end", "overlap"):
        p = sub.add_parser(name)
        p.add_argument("--steps", type=int, default=30_000)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--variants", type=int, nargs="+", default=None,
                       help="run only these variants (their indices in the table's order, from 0)")
    args = parser.parse_args()
    if args.part == "throughput":
        from prefect.testing.utilities import prefect_test_harness

        with prefect_test_harness(server_startup_timeout=120):
            rows = throughput(args)
    else:
        rows = {"end-to-end": end_to_end, "overlap": overlap}[args.part](args)
    OUT.mkdir(parents=True, exist_ok=True)
    name = args.part + ("-v" + "-".join(map(str, args.variants)) if getattr(args, "variants", None) else "")
    (OUT / f"{name}.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
