"""Start-up and shut-down cost of ``gear run``, and its share of ``make run``.

    python bench/startup.py [--repeats 3] [--src DIR] [--baseline-src DIR]

Runs ``gear run --steps 2000`` (the warm start and one round, Four Rooms, GEAR, oracle
labels) ``repeats`` times from the source tree ``--src`` (default: this checkout), each
in a fresh data dir, with one ``GEAR_HOME`` (prepared as ``make install`` prepares it)
and one ``PREFECT_HOME`` per tree (after one untimed warm-up run that builds Prefect's
database, as a user's first run does), and measures the command's wall time
from outside. Start-up + shut-down = wall - the rounds' own time (``time_round_s`` of
each round's record: collection, training, evaluation, labels). The share of ``make
run`` is that cost over the projected wall of the 30-round default run (start-up +
shut-down + round 0 + 29 x round 1). With ``--baseline-src`` (e.g. a worktree of an
older commit) the same is measured for that tree in the same session, interleaved.
Medians are reported.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_run(src: Path, python: str, threads: str, gear_home: str, prefect_home: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="gear-startup-") as tmp:
        env = dict(os.environ, PYTHONPATH=str(src), PREFECT_HOME=prefect_home, GEAR_TORCH_THREADS=threads,
                   GEAR_HOME=gear_home)
        env.pop("PREFECT_API_URL", None)
        cmd = [python, "-P", "-c", "import sys; from flows.entry import main; sys.exit(main())",
               "run", "--steps", "2000", "--data-dir", f"{tmp}/data", "--run-id", "startup"]
        started = time.perf_counter()
        done = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - started
        if done.returncode != 0:
            raise RuntimeError(f"gear run failed ({done.returncode}):\n{done.stderr[-3000:]}")
        rounds = [json.loads((Path(tmp) / f"data/runs/startup/records/round-{r:06d}.json").read_text())["metrics"]
                  for r in (0, 1)]
    t0, t1 = rounds[0]["time_round_s"], rounds[1]["time_round_s"]
    overhead = wall - t0 - t1
    return {"wall_s": wall, "round0_s": t0, "round1_s": t1, "startup_shutdown_s": overhead,
            "make_run_share": overhead / (overhead + t0 + 29 * t1)}


def summary(rows: list[dict]) -> dict:
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--src", type=Path, default=ROOT)
    parser.add_argument("--baseline-src", type=Path, default=None)
    parser.add_argument("--threads", default="2", help="GEAR_TORCH_THREADS of the runs")
    args = parser.parse_args()
    python = str(ROOT / ".venv/bin/python")
    trees = {"this": args.src} | ({"baseline": args.baseline_src} if args.baseline_src else {})
    rows: dict[str, list[dict]] = {k: [] for k in trees}
    gear_home = tempfile.mkdtemp(prefix="gear-startup-home-")  # shared, as a machine's ~/.local/share/gear
    for src in trees.values():  # what `make install` does: the empty MLflow store template, where the tree has one
        subprocess.run([python, "-c", "import infra.tracking as t; getattr(t, 'empty_store_template', lambda: 0)()"],
                       cwd=src, env=dict(os.environ, GEAR_HOME=gear_home, PYTHONPATH=str(src),
                                         MLFLOW_LOGGING_LEVEL="WARNING"), check=True)
    prefect_homes = {name: tempfile.mkdtemp(prefix=f"gear-startup-prefect-{name}-") for name in trees}
    for name, src in trees.items():  # a user's first run also builds Prefect's database: not counted
        one_run(src, python, args.threads, gear_home, prefect_homes[name])
    for i in range(args.repeats):
        for name, src in trees.items():
            row = one_run(src, python, args.threads, gear_home, prefect_homes[name])
            rows[name].append(row)
            print(f"{name:8s} #{i + 1}: wall {row['wall_s']:.1f} s, rounds {row['round0_s']:.1f} + {row['round1_s']:.1f} s, "
                  f"start-up + shut-down {row['startup_shutdown_s']:.1f} s", flush=True)
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f} (1 min)")
    for name, found in rows.items():
        m = summary(found)
        print(f"{name:8s} median of {len(found)}: start-up + shut-down {m['startup_shutdown_s']:.1f} s "
              f"(wall {m['wall_s']:.1f} s, rounds {m['round0_s']:.1f} + {m['round1_s']:.1f} s); "
              f"share of make run (projected 30 rounds) {100 * m['make_run_share']:.1f}%")
    if "baseline" in rows:
        ratio = summary(rows["this"])["startup_shutdown_s"] / summary(rows["baseline"])["startup_shutdown_s"]
        print(f"start-up + shut-down, this / baseline: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
