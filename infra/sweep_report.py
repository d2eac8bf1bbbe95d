"""The report of a sweep (seeds x methods x envs): tables and a success-curve figure.

Pure reporting: rows and curves in, text and PNG out; nothing here runs or tracks.

A row is one run of the sweep (``ROW_FIELDS``): its env, method and seed, the success
rate from rho_0 at its last checkpoint (``final_success``, with its 95% Wilson interval
``final_success_low`` .. ``final_success_high``) and at its best one,
the greedy success at the last checkpoint (and the greedy policy's with a memory of the
moves tried, ``final_memory_success``: ``RunConfig.eval_memory``), the share of commanded sub-goals reached
(``subgoals_reached``, the mean over rounds: of the policy's sub-goal commands, one
every ``exploration.subgoal_every`` steps or after reaching one, those it reached, the
task goal included; for the PPO baselines, which command the task goal once an episode,
the share of episodes that reached it), labels used, env steps, wall time, the
run's id and its MLflow run id, and whether this invocation of the sweep trained it
(``ran``) or found it finished. A curve is a run's ``eval_success_rate`` as
``[(env steps, value), ...]``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

ROW_FIELDS = ("env", "method", "seed", "final_success", "final_success_low", "final_success_high", "best_success",
              "final_greedy_success", "final_memory_success", "subgoals_reached", "labels", "env_steps", "wall_s", "run_id", "mlflow_run_id",
              "ran")
AGGREGATE_FIELDS = ("env", "method", "seeds", "mean_final_success", "mean_best_success", "final_success_per_seed",
                    "mean_subgoals_reached", "mean_labels")

Curve = Sequence[tuple[float, float]]


def _fmt(value: float, digits: int = 2) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _mean(values: Sequence[float]) -> float:
    kept = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(kept)) if kept else float("nan")


def aggregate_rows(rows: list[dict]) -> list[dict]:
    """One entry per (env, method), in the order the rows first name them: the seeds,
    mean final and best success, the finals per seed (in seed order), mean labels."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["env"], row["method"]), []).append(row)
    out = []
    for (env, method), group in groups.items():
        group = sorted(group, key=lambda r: r["seed"])
        out.append({"env": env, "method": method, "seeds": [r["seed"] for r in group],
                    "mean_final_success": _mean([r["final_success"] for r in group]),
                    "mean_best_success": _mean([r["best_success"] for r in group]),
                    "final_success_per_seed": [r["final_success"] for r in group],
                    "mean_subgoals_reached": _mean([r.get("subgoals_reached", float("nan")) for r in group]),
                    "mean_labels": _mean([float(r["labels"]) for r in group])})
    return out


def aggregate_table_markdown(rows: list[dict]) -> str:
    """The table per (env, method): mean final success, the finals per seed, mean best
    success, mean share of sub-goals reached, mean labels."""
    lines = ["| env | method | seeds | final success (mean) | final per seed | best success (mean) "
             "| sub-goals reached (mean) | labels (mean) |", "|---|---|---|---|---|---|---|---|"]
    for a in aggregate_rows(rows):
        per_seed = ", ".join(_fmt(v) for v in a["final_success_per_seed"])
        lines.append(f"| {a['env']} | {a['method']} | {', '.join(map(str, a['seeds']))} | "
                     f"{_fmt(a['mean_final_success'])} | {per_seed} | {_fmt(a['mean_best_success'])} | "
                     f"{_fmt(a['mean_subgoals_reached'])} | {_fmt(a['mean_labels'], 0)} |")
    return "\n".join(lines) + "\n"


def runs_table_markdown(rows: list[dict]) -> str:
    """The table with one line per run."""
    lines = ["| env | method | seed | final success [95% interval] | greedy / with memory | best success | labels "
             "| env steps | wall s | run id | MLflow run id |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        interval = f" [{_fmt(r.get('final_success_low'))}, {_fmt(r.get('final_success_high'))}]"
        modes = f"{_fmt(r.get('final_greedy_success'))} / {_fmt(r.get('final_memory_success'))}"
        lines.append(f"| {r['env']} | {r['method']} | {r['seed']} | {_fmt(r['final_success'])}{interval} | {modes} | "
                     f"{_fmt(r['best_success'])} | {r['labels']} | {r['env_steps']} | {_fmt(r['wall_s'], 0)} | "
                     f"{r['run_id']} | {r['mlflow_run_id']} |")
    return "\n".join(lines) + "\n"


def results_table_markdown(rows: list[dict], pending: Sequence[str] = ()) -> str:
    """The sweep's results as markdown: the table per (env, method), then the one per run.
    ``pending``: the run ids still training, for a report written while the sweep goes
    on (named in a first paragraph; the tables hold the finished runs only)."""
    head = ""
    if pending:
        head = (f"Partial report: {len(rows)} of {len(rows) + len(pending)} runs finished, written again as each "
                f"run ends. Not finished yet: {', '.join(pending)}.\n\n")
    return (head + "## Per env and method (success from rho_0)\n\n" + aggregate_table_markdown(rows)
            + "\n## Per run\n\n" + runs_table_markdown(rows))


def results_csv(rows: list[dict]) -> str:
    """The rows as CSV, one line per run, columns ``ROW_FIELDS``."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=ROW_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return buf.getvalue()


def _json_safe(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def results_json(rows: list[dict], curves: Mapping[str, Mapping[str, Mapping[object, Curve]]] | None = None) -> str:
    """``{"rows": [...], "aggregated": [...], "curves": [...]}`` as JSON (a value not
    measured is null); ``curves`` as one entry per run, ``{"env", "method", "seed",
    "curve": [[env steps, success], ...]}``, so the file alone rebuilds the figure
    (``read_results_json``)."""
    entries = [{"env": env, "method": method, "seed": seed, "curve": [[float(x), float(y)] for x, y in curve]}
               for env, methods in (curves or {}).items() for method, seeds in methods.items()
               for seed, curve in seeds.items()]
    return json.dumps(_json_safe({"rows": [{k: r.get(k, float("nan")) for k in ROW_FIELDS} for r in rows],
                                  "aggregated": aggregate_rows(rows), "curves": entries}), indent=2) + "\n"


def read_results_json(documents: Sequence[tuple[str, str]]) -> tuple[list[dict], dict]:
    """The rows and curves (``{env: {method: {seed: curve}}}``) of one or more
    ``results_json`` documents, given as (name, text) pairs, merged: e.g. the finished
    runs of one sweep kept from several sessions; a run (env, method, seed) named again
    is taken from the later document. A document without curves adds rows only; one
    that is not such a document raises ValueError naming it and what is wrong."""
    rows: dict[tuple, dict] = {}
    curves: dict = {}
    for name, text in documents:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{name}: not JSON ({exc}); expected a sweep's results.json") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("rows"), list):
            raise ValueError(f"{name}: no 'rows' list; expected a sweep's results.json")
        for i, row in enumerate(doc["rows"]):
            missing = [k for k in ("env", "method", "seed", "final_success") if k not in row]
            if missing:
                raise ValueError(f"{name}: row {i} lacks {', '.join(missing)}")
            rows[(row["env"], row["method"], row["seed"])] = {k: (float("nan") if v is None else v)
                                                              for k, v in row.items()}
        for i, entry in enumerate(doc.get("curves", [])):
            missing = [k for k in ("env", "method", "seed", "curve") if k not in entry]
            if missing:
                raise ValueError(f"{name}: curve {i} lacks {', '.join(missing)}")
            curves.setdefault(entry["env"], {}).setdefault(entry["method"], {})[entry["seed"]] = [
                (x, y) for x, y in entry["curve"]]
    return list(rows.values()), curves


def curve_band(seed_curves: Mapping[object, Curve]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, low, high) over the seeds' curves: at each step the mean, minimum
    and maximum over seeds.

    Seeds with the same config are evaluated at the same steps. Where the steps differ,
    ``steps`` is the union of the seeds' steps within the range every seed covers
    (from the latest first step to the earliest last step), and each seed is linearly
    interpolated onto them (exact at its own steps). Seeds with an empty curve are left
    out; with no seed left, or no range every seed covers, the arrays are empty."""
    curves = []
    for points in seed_curves.values():
        if len(points):
            pts = np.asarray(sorted(points), dtype=float)
            curves.append((pts[:, 0], pts[:, 1]))
    if not curves:
        empty = np.empty(0)
        return empty, empty, empty, empty
    start, end = max(s[0] for s, _ in curves), min(s[-1] for s, _ in curves)
    steps = np.unique(np.concatenate([s for s, _ in curves]))
    steps = steps[(steps >= start) & (steps <= end)]
    values = np.stack([np.interp(steps, s, v) for s, v in curves]) if len(steps) else np.empty((len(curves), 0))
    return steps, values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def success_curve_figure(curves: Mapping[str, Mapping[str, Mapping[object, Curve]]], path: str | Path,
                         dpi: int = 120) -> Path:
    """The success-curve figure of a sweep as a PNG at ``path``.

    ``curves`` is ``{env: {method: {seed: [(env steps, eval_success_rate), ...]}}}``.
    One panel per env, side by side with a shared y axis in [0, 1.05]; one line per
    method (the mean over seeds, see ``curve_band``) with a shaded band from the
    lowest to the highest seed, the same colour for a method in every panel."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from infra.run_figures import env_steps_formatter

    envs = list(curves)
    if not envs:
        raise ValueError("success_curve_figure needs at least one env's curves, got none")
    methods = list(dict.fromkeys(m for env in envs for m in curves[env]))
    colours = {m: matplotlib.colormaps["tab10"](i % 10) for i, m in enumerate(methods)}
    with matplotlib.rc_context({"font.size": 11, "axes.titlesize": 13, "axes.labelsize": 11, "legend.fontsize": 10}):
        fig = Figure(figsize=(5.2 * len(envs), 4.2))
        FigureCanvasAgg(fig)  # the Agg backend, without pyplot's global state
        axes = fig.subplots(1, len(envs), sharey=True, squeeze=False)
        for ax, env in zip(axes[0], envs):
            for method, seed_curves in curves[env].items():
                steps, mean, low, high = curve_band(seed_curves)
                if not len(steps):
                    continue
                n = sum(1 for c in seed_curves.values() if len(c))
                ax.plot(steps, mean, marker="o", markersize=3.5, linewidth=1.8, color=colours[method],
                        clip_on=False, zorder=3, label=f"{method} ({n} seed{'s' if n != 1 else ''})")
                ax.fill_between(steps, low, high, color=colours[method], alpha=0.18, linewidth=0)
            ax.set_title(env)
            ax.set_xlabel("env steps")
            ax.set_ylim(0.0, 1.05)
            ax.grid(True, alpha=0.3)
            ax.xaxis.set_major_formatter(env_steps_formatter())
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", frameon=True)
        axes[0][0].set_ylabel("success rate from rho_0")
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    return path
