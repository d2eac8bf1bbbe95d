"""Benchmark: labels (and dollars) a label schedule needs for GEAR to reach 90% success from rho_0.

    .venv/bin/python bench/label_budget.py --env four_rooms --steps 20000 --seeds 0 1 2 \\
        --variant today= --variant lean="labels_per_round=25 max_labels=300" --jobs 2

Each variant is a set of `gear run --set` overrides (space-separated KEY=VALUE; empty for
the defaults), run for every seed as a real `gear run` process (one torch thread, ``--jobs``
at a time) in <out>/<variant>/ (default bench/results/label_budget_<env>); a run that is
already finished is read back, not trained again. Every run evaluates every round
(or every ``--eval-every`` rounds; ``--eval-episodes`` at most, no video) so that the first checkpoint at 0.9 is
found to the round. Prints a markdown table per variant and seed: env steps and labels held
at the first checkpoint >= 0.9 (sampled policy, the reported rate) with its Wilson 95%
interval, the greedy rate there, the lowest sampled rate after it, the final rates, and the
dollars those labels would cost as MTurk HITs at the project's MTurk defaults (reward,
questions and controls per HIT, assignments; MTurk's fees as ``infra.mturk_client``
charges them), every answer kept.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THRESHOLD = 0.9


def parse_variant(text: str) -> tuple[str, list[str]]:
    name, _, sets = text.partition("=")
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise SystemExit(f"--variant {text!r}: expected NAME=\"KEY=VALUE ...\" with a plain name")
    return name, shlex.split(sets)


def run_one(out: Path, variant: str, sets: list[str], env: str, steps: int, seed: int, eval_episodes: int,
            eval_every: int = 1) -> dict:
    data_dir = out / variant
    data_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-c", "import sys; from flows.entry import main; sys.exit(main())", "run", "--env", env, "--steps", str(steps), "--seed", str(seed),
           "--data-dir", str(data_dir), "--run-id", f"s{seed}",
           "--set", f"eval_every_rounds={eval_every}", "--set", f"eval_episodes={eval_episodes}", "--set", "eval_video_frames=0"]
    for s in sets:
        cmd += ["--set", s]
    log = data_dir / f"s{seed}.log"
    started = time.time()
    with open(log, "a") as fh:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT,
                            env={**os.environ, "GEAR_TORCH_THREADS": "1", "PYTHONPATH": str(ROOT)}).returncode
    if rc != 0:
        raise SystemExit(f"{variant} seed {seed} failed (rc {rc}); see {log}")
    return {"variant": variant, "seed": seed, "wall_s": time.time() - started, **read_run(data_dir, f"s{seed}")}


def read_run(data_dir: Path, run_id: str, extra: tuple[str, ...] = ()) -> dict:
    """Success and label histories of a finished run (and of the ``extra`` metrics, by
    name), from its MLflow store."""
    import json

    import mlflow

    state = json.loads((data_dir / "runs" / run_id / "run.json").read_text())
    client = mlflow.MlflowClient(state["tracking_uri"])
    rid = state["mlflow_run_id"]
    hist = lambda key: {m.step: m.value for m in client.get_metric_history(rid, key)}  # noqa: E731
    return {"success": hist("eval_success_rate"), "greedy": hist("eval_greedy_success_rate"),
            "memory": hist("eval_memory_success_rate"),
            "lo": hist("eval_success_low"), "hi": hist("eval_success_high"), "labels": hist("labels_total"),
            **{key: hist(key) for key in extra}}


def summarise(row: dict) -> dict:
    steps = sorted(row["success"])
    first = next((s for s in steps if row["success"][s] >= THRESHOLD), None)
    after = [row["success"][s] for s in steps if first is not None and s > first]
    labels_at = lambda s: row["labels"].get(s, max([v for k, v in row["labels"].items() if k <= s], default=0))  # noqa: E731
    return {
        "first_steps": first, "first_labels": labels_at(first) if first is not None else None,
        "first_ci": (row["lo"].get(first), row["hi"].get(first)) if first is not None else None,
        "first_greedy": row["greedy"].get(first) if first is not None else None,
        "min_after": min(after) if after else None,
        "final": row["success"][steps[-1]] if steps else None, "final_greedy": row["greedy"].get(steps[-1]) if steps else None,
        "final_memory": row.get("memory", {}).get(steps[-1]) if steps else None,
        "labels_total": labels_at(steps[-1]) if steps else 0, "curve": [(s, row["success"][s]) for s in steps],
    }


def dollars(labels: float) -> float:
    """What ``labels`` answered comparisons cost as MTurk HITs at the project's defaults."""
    from infra.mturk_client import MTurkConfig  # its cost_per_hit follows MTurk's price list

    config = MTurkConfig()
    hits = labels / config.targets_per_hit
    return float(config.cost_per_hit) * hits


def table(rows: list[dict]) -> str:
    lines = ["| variant | seed | env steps to 0.9 | labels then | success there [95% CI] | greedy there | "
             "lowest after | final (greedy, with memory) | labels at end | $ to 0.9 | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        s = summarise(row)
        f = lambda v, fmt="{:.2f}": "-" if v is None else fmt.format(v)  # noqa: E731
        ci = f"[{s['first_ci'][0]:.2f}, {s['first_ci'][1]:.2f}]" if s["first_ci"] and s["first_ci"][0] is not None else ""
        first_rate = row["success"].get(s["first_steps"]) if s["first_steps"] is not None else None
        lines.append(f"| {row['variant']} | {row['seed']} | {f(s['first_steps'], '{:.0f}')} | "
                     f"{f(s['first_labels'], '{:.0f}')} | {f(first_rate)} {ci} | {f(s['first_greedy'])} | "
                     f"{f(s['min_after'])} | {f(s['final'])} ({f(s['final_greedy'])}, {f(s['final_memory'])}) | {s['labels_total']:.0f} | "
                     f"{f(dollars(s['first_labels']) if s['first_labels'] is not None else None)} | {row['wall_s']:.0f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="four_rooms")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variant", action="append", default=[], metavar='NAME="KEY=VALUE ..."')
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--eval-every", type=int, default=1, help="rounds between evaluations")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    variants = [parse_variant(v) for v in (args.variant or ["today="])]
    out = Path(args.out or ROOT / "bench" / "results" / f"label_budget_{args.env}")
    jobs = [(name, sets, seed) for name, sets in variants for seed in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda j: run_one(out, j[0], j[1], args.env, args.steps, j[2], args.eval_episodes,
                                                  args.eval_every), jobs))
    print(table(rows))
    for row in rows:
        curve = " ".join(f"{s / 1000:.0f}k:{v:.2f}" for s, v in summarise(row)["curve"])
        print(f"- {row['variant']} s{row['seed']}: {curve}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
