"""The paper's comparison (issue 11) from sweep reports kept across sessions.

On this 2-core machine the comparison (6 methods x 4 envs x 3 seeds) takes days, longer
than any one session, and a session's data dir does not outlive it. Each session's
finished runs are kept as the sweep's own ``results.json`` (rows and curves, see
``infra.sweep_report.results_json``) under ``bench/comparison/``; this merges them
(a run named again is taken from the later file) into the table and the figure:

    .venv/bin/python bench/comparison.py bench/comparison/*.json --out bench/comparison

writes ``comparison.md`` (per env and method: seeds, final success per seed, mean final
and best success, the first env steps at which each seed read >= 0.9, the share of
commanded sub-goals reached, labels; then one line per run) and
``success_curves.png`` (one panel per env, one line per method, a band over seeds).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from infra.sweep_report import read_results_json, results_table_markdown, success_curve_figure  # noqa: E402

THRESHOLD = 0.9


def first_at(curve, threshold: float = THRESHOLD) -> float | None:
    """The first env steps at which ``curve`` reads ``threshold`` or more (None: never)."""
    return next((x for x, y in sorted(curve) if y >= threshold), None)


def steps_to_threshold_markdown(curves: dict) -> str:
    """Per env and method, each seed's first env steps at >= 0.9 ("-": not reached)."""
    lines = [f"| env | method | first env steps at >= {THRESHOLD} per seed |", "|---|---|---|"]
    for env, methods in curves.items():
        for method, seeds in methods.items():
            cells = []
            for seed in sorted(seeds):
                at = first_at(seeds[seed])
                cells.append(f"s{seed}: {'-' if at is None else f'{at / 1000:g}k'}")
            lines.append(f"| {env} | {method} | {', '.join(cells)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", type=Path, help="sweep results.json files, merged in order")
    parser.add_argument("--out", type=Path, required=True, help="folder for comparison.md and success_curves.png")
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.files if not f.is_file()]
    if missing:
        parser.error(f"no such results file: {', '.join(missing)}")
    try:
        rows, curves = read_results_json([(str(f), f.read_text()) for f in args.files])
    except ValueError as exc:
        parser.error(str(exc))
    if not rows:
        parser.error("the results files hold no runs")
    rows.sort(key=lambda r: (r["env"], r["method"], r["seed"]))
    args.out.mkdir(parents=True, exist_ok=True)
    text = (results_table_markdown(rows) + "\n## Env steps to 0.9 (success from rho_0)\n\n"
            + steps_to_threshold_markdown(curves))
    (args.out / "comparison.md").write_text(text)
    if curves:
        success_curve_figure(curves, args.out / "success_curves.png")
    print(text)
    print(f"{len(rows)} runs from {len(args.files)} files: {args.out / 'comparison.md'}"
          + (f", {args.out / 'success_curves.png'}" if curves else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
