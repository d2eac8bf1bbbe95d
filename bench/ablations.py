"""Benchmark: the paper's ablations of GEAR (issue 10), success from rho_0 against env steps.

    .venv/bin/python bench/ablations.py --env four_rooms --steps 30000 --seeds 0 1 2 --jobs 2 [--only k-1 k-10]
    .venv/bin/python bench/ablations.py --report          # table and figure from what is kept

Four factors, each against the defaults (tabular density, threshold 5, a sub-goal every
5 steps, stationary steps kept, 1000 random warm-up steps), as the paper ablates them:
the reachable threshold epsilon (1 / 5 / 10 / 20 pair counts), the sub-goal frequency k
(1 / 5 / 10 / 20 steps), removing the redundant (stationary) steps before they are stored
(``exploration.keep_blocked=false``, the GEAR code's way) and more random warm-up data
(5000 steps instead of 1000; the run's step budget is the same, the warm-up counts in it).

Each variant and seed is a real ``gear run`` process (one torch thread, ``--jobs`` at a
time, evaluated every ``--eval-every`` rounds with ``--eval-episodes`` at most) in
``<out>/<variant>/`` (see ``bench/label_budget.py``, whose runner this uses). A session's
data dir does not outlive it on this machine and the whole grid takes longer than a
session, so each finished run's curves are merged into ``bench/ablations/<env>.json``
(tracked) as soon as it finishes, with the commit that ran it; ``--report`` writes
``bench/ablations/<env>.md`` (the table) and ``bench/ablations/<env>.png`` (one panel per
factor, the mean over seeds with a band from the lowest to the highest seed) from it.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from label_budget import THRESHOLD, run_one, summarise  # noqa: E402

# factor -> [(variant name, value shown, --set overrides)]; "default" is in every factor
DEFAULT = ("default", [])
FACTORS: dict[str, list[tuple[str, str, list[str]]]] = {
    "reachable threshold": [("threshold-1", "1", ["density.threshold=1"]), ("default", "5 (default)", []),
                            ("threshold-10", "10", ["density.threshold=10"]),
                            ("threshold-20", "20", ["density.threshold=20"])],
    "sub-goal every k steps": [("k-1", "1", ["exploration.subgoal_every=1"]), ("default", "5 (default)", []),
                               ("k-10", "10", ["exploration.subgoal_every=10"]),
                               ("k-20", "20", ["exploration.subgoal_every=20"])],
    "stationary steps": [("default", "kept (default)", []),
                         ("stationary-removed", "removed", ["exploration.keep_blocked=false"])],
    "random warm-up": [("default", "1000 steps (default)", []), ("warmup-5000", "5000 steps", ["warmup_steps=5000"])],
}
# what shared/docs/REFERENCE.md says of each factor (the paper's trend where it is given)
PAPER_TREND = {
    "reachable threshold": "tabular epsilon 5 chosen from 1 / 5 / 10 / 20 (REFERENCE.md gives no per-value trend)",
    "sub-goal every k steps": "5 and 10 best, 1 and 20 worse",
    "stationary steps": "the paper stores trajectories without them (no ablation number in REFERENCE.md)",
    "random warm-up": "a few teleoperated or random trajectories seed the buffer (no ablation number in REFERENCE.md)",
}


def variants() -> dict[str, list[str]]:
    """Every variant's ``--set`` overrides, by name, in the order of FACTORS."""
    out: dict[str, list[str]] = {}
    for rows in FACTORS.values():
        for name, _, sets in rows:
            out.setdefault(name, sets)
    return out


def results_path(env: str) -> Path:
    return HERE / "ablations" / f"{env}.json"


def load(path: Path, env: str) -> dict:
    return json.loads(path.read_text()) if path.exists() else {"env": env, "runs": {}}


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def keep(path: Path, env: str, steps: int, row: dict) -> None:
    """Merge one finished run into the kept file (a run named again replaces the old one)."""
    entry = {"variant": row["variant"], "seed": row["seed"], "steps": steps, "commit": commit(),
             "sets": variants()[row["variant"]], "wall_s": round(row["wall_s"], 1),
             **{key: {str(int(k)): round(v, 4) for k, v in sorted(row[key].items())}
                for key in ("success", "greedy", "memory", "lo", "hi", "labels")}}
    path.parent.mkdir(parents=True, exist_ok=True)
    # called from the main thread only; the lock file keeps two instances of this script
    # (other variants, same env) from losing each other's runs between their read and write
    with open(path.with_suffix(".lock"), "w") as lock_file:
        fcntl.flock(lock_file, fcntl.LOCK_EX)
        data = load(path, env)
        data["runs"][f"{row['variant']}/s{row['seed']}"] = entry
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        tmp.replace(path)


def curve(entry: dict, key: str = "success") -> list[tuple[int, float]]:
    return sorted((int(k), v) for k, v in entry[key].items())


def summary(entry: dict) -> dict:
    """label_budget's reading of a run (steps to 0.9 sampled, the lowest checkpoint after it,
    the final rate) plus the mean over the last third of the checkpoints."""
    sums = summarise({key: dict(curve(entry, key)) for key in ("success", "greedy", "memory", "lo", "hi", "labels")})
    tail = [v for _, v in sums["curve"][len(sums["curve"]) - max(1, len(sums["curve"]) // 3):]]
    return {"first": sums["first_steps"], "lowest_after": sums["min_after"], "final": sums["final"],
            "tail": sum(tail) / len(tail) if tail else None}


def report_markdown(data: dict) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    lines = [f"| factor | value | seeds | env steps to {THRESHOLD} per seed | lowest after it per seed | "
             "final per seed | mean final | mean over the last third of checkpoints | paper (REFERENCE.md) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for factor, rows in FACTORS.items():
        for i, (name, value, _) in enumerate(rows):
            entries = sorted((e for e in data["runs"].values() if e["variant"] == name), key=lambda e: e["seed"])
            sums = [summary(e) for e in entries]
            firsts = ", ".join("never" if s["first"] is None else f"{s['first'] / 1000:.0f}k" for s in sums) or "-"
            lowest = ", ".join(fmt(s["lowest_after"]) for s in sums) or "-"
            finals = ", ".join(fmt(s["final"]) for s in sums) or "-"
            mean = lambda key: (sum(s[key] for s in sums) / len(sums)) if sums else None  # noqa: E731
            seeds = ", ".join(str(e["seed"]) for e in entries) or "not run"
            lines.append(f"| {factor if i == 0 else ''} | {value} | {seeds} | {firsts} | {lowest} | {finals} | "
                         f"{fmt(mean('final'))} | {fmt(mean('tail'))} | {PAPER_TREND[factor] if i == 0 else ''} |")
    lines.append("")
    lines.append("Per run (sampled success at each checkpoint; commit):")
    for key, e in sorted(data["runs"].items()):
        points = " ".join(f"{s / 1000:.0f}k:{v:.2f}" for s, v in curve(e))
        lines.append(f"- {key} ({e['commit']}, {e['wall_s'] / 60:.0f} min): {points}")
    return "\n".join(lines) + "\n"


def report(path: Path, env: str) -> tuple[Path, Path]:
    from infra.sweep_report import success_curve_figure

    data = load(path, env)
    if not data["runs"]:
        raise SystemExit(f"no finished ablation runs kept in {path}; run the grid first")
    md = path.with_suffix(".md")
    md.write_text(f"# Ablations on {env} (`bench/ablations.py --report`)\n\n" + report_markdown(data))
    # the defaults' line is labelled alike (so coloured alike) in every panel; the panel's
    # title says which value the default is
    curves = {f"{factor} (default {next(v for n, v, _ in rows if n == 'default').replace(' (default)', '')})":
              {("default" if name == "default" else value):
               {e["seed"]: curve(e) for e in data["runs"].values() if e["variant"] == name}
               for name, value, _ in rows}
              for factor, rows in FACTORS.items()}
    curves = {f: {v: seeds for v, seeds in values.items() if seeds} for f, values in curves.items()}
    png = success_curve_figure({f: v for f, v in curves.items() if v}, path.with_suffix(".png"))
    return md, png


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="four_rooms")
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--only", nargs="+", default=None, metavar="VARIANT",
                        help=f"run these variants only (of: {', '.join(variants())})")
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--eval-every", type=int, default=2, help="rounds between evaluations")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=None, help="data dir of the runs (default bench/results/ablations_<env>)")
    parser.add_argument("--keep-file", default=None,
                        help="where finished runs are merged (default bench/ablations/<env>.json)")
    parser.add_argument("--report", action="store_true", help="only write the table and figure from what is kept")
    parser.add_argument("--rerun", action="store_true", help="run variants already kept for this env again")
    args = parser.parse_args()
    path = Path(args.keep_file) if args.keep_file else results_path(args.env)
    failed = []
    if not args.report:
        known = variants()
        names = args.only or list(known)
        unknown = [n for n in names if n not in known]
        if unknown:
            raise SystemExit(f"--only {' '.join(unknown)}: unknown variant; accepted: {', '.join(known)}")
        kept = load(path, args.env)["runs"]
        jobs = [(n, s) for s in args.seeds for n in names if args.rerun or f"{n}/s{s}" not in kept]
        out = Path(args.out or ROOT / "bench" / "results" / f"ablations_{args.env}")
        print(f"{len(jobs)} runs to go ({args.jobs} at a time): {', '.join(f'{n}/s{s}' for n, s in jobs)}", flush=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            futures = {pool.submit(run_one, out, n, known[n], args.env, args.steps, s, args.eval_episodes,
                                   args.eval_every): (n, s) for n, s in jobs}
            for done, future in enumerate(as_completed(futures), 1):
                try:
                    row = future.result()
                except SystemExit as exc:  # run_one's message names the run and its log
                    failed.append(str(exc))
                    print(f"[{done}/{len(jobs)}] {exc}", flush=True)
                    continue
                keep(path, args.env, args.steps, row)
                print(f"[{done}/{len(jobs)}] {row['variant']}/s{row['seed']} kept ({row['wall_s'] / 60:.0f} min)",
                      flush=True)
    md, png = report(path, args.env)
    print(md.read_text())
    print(f"figure: {png}")
    if failed:
        print(f"{len(failed)} run(s) failed:\n" + "\n".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
