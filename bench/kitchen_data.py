"""What a Kitchen run's data shows (issue 10): per block of env steps, how far the
microwave door was opened in collection and in evaluation, the share of random steps,
the share of commanded sub-goals reached, the fingertip's distance to the handle's hook
point, and the success from rho_0 the evaluations logged (the sampled policy, as reported,
and the greedy one beside it), then the evaluations as one line.

    .venv/bin/python bench/kitchen_data.py results/kitchen --run kitchen-gear-s0 --block 10000

DATA_DIR is a run's data dir (``--data-dir`` of ``gear run``/``gear sweep``); ``--run``
picks runs by a substring of their id (every Kitchen run when left out). The table is
printed as Markdown, one row per ``--block`` env steps of each run.

The door angle is state dimension 3 (0 closed, negative open; the task's goal
-0.75 rad, success within 0.15 of the oracle distance). "opened past" columns count the
stored collection steps whose door angle lies below -0.25 / -0.5 / -0.7 rad.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.kitchen import hook_point  # noqa: E402
from infra.datasets import evaluations, trajectories  # noqa: E402

OPEN_MARKS = (-0.25, -0.5, -0.7)


def _records(run_dir: Path, kind: str) -> list[dict]:
    """The run's ``kind`` records in round order, each with its round (from the file name,
    ``<kind>-<round>[-c<collector>].json``) as ``_round``."""
    out = []
    for path in sorted((run_dir / "records").glob(f"{kind}-*.json")):
        record = json.loads(path.read_text())
        record["_round"] = int(path.stem.split("-")[1])
        out.append(record)
    return out


def markdown(table: pd.DataFrame) -> str:
    """``table`` as a Markdown table, floats to 2 decimals, NaN as '-'."""
    def cell(v) -> str:
        if isinstance(v, float):
            return "-" if np.isnan(v) else f"{v:.2f}"
        return str(v)
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def block_table(steps: pd.DataFrame, evals: pd.DataFrame, collects: list[dict], rounds: list[dict],
                block: int) -> pd.DataFrame:
    """One row per ``block`` env steps of one run's stored steps (in order), its
    evaluation rows, its collect records and its round records (both in round order)."""
    steps = steps.sort_values(["shard_id", "collector", "row"]).reset_index(drop=True)
    taken = np.cumsum([c["stats"]["steps_taken"] for c in collects])  # env steps when each collect ended
    of_round = np.array([c["_round"] for c in collects])
    reached = np.array([c["stats"]["subgoals_reached"] for c in collects], dtype=float)
    chosen = np.array([c["stats"]["subgoal_choices"] for c in collects], dtype=float)
    success = {int(r["metrics"]["env_steps"]): r["metrics"].get("eval_success_rate") for r in rounds}
    greedy = {int(r["metrics"]["env_steps"]): r["metrics"].get("eval_greedy_success_rate") for r in rounds}
    angle = steps["obs_3"].to_numpy()
    hook = hook_point(angle)
    tip = steps[["obs_0", "obs_1", "obs_2"]].to_numpy()
    steps["hook_dist"] = np.linalg.norm(tip - hook, axis=1)
    rows = []
    top = int(taken[-1]) if len(taken) else 0
    for lo in range(0, top, block):
        hi = lo + block
        # the collects whose last step falls in the block, and the shards they wrote (a
        # round's shard id is its round)
        idx = np.flatnonzero((taken > lo) & (taken <= hi))
        rounds_in = set(of_round[idx].tolist())
        part = steps[steps["shard_id"].isin(rounds_in)]
        ev = evals[(evals["env_steps"] > lo) & (evals["env_steps"] <= hi) & (evals["mode"] == "sampled")]
        row = {
            "env steps": f"{lo // 1000}k-{hi // 1000}k",
            "stored": len(part),
            "random share": float(part["random_exploration"].mean()) if len(part) else np.nan,
            "min door angle": float(part["obs_3"].min()) if len(part) else np.nan,
        }
        for mark in OPEN_MARKS:
            row[f"opened past {mark:g}"] = int((part["obs_3"] < mark).sum())
        row["median tip-hook m"] = float(part["hook_dist"].median()) if len(part) else np.nan
        row["sub-goals reached"] = float(reached[idx].sum() / chosen[idx].sum()) if chosen[idx].sum() else np.nan
        row["eval min door angle"] = float(ev["obs_3"].min()) if len(ev) else np.nan
        evals_in = [v for k, v in sorted(success.items()) if lo < k <= hi and v is not None]
        row["eval success (last)"] = evals_in[-1] if evals_in else np.nan
        greedy_in = [v for k, v in sorted(greedy.items()) if lo < k <= hi and v is not None]
        row["greedy (last)"] = greedy_in[-1] if greedy_in else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def curve(rounds: list[dict]) -> str:
    """The run's evaluations as one line: env steps, sampled / greedy success from rho_0."""
    points = []
    for r in rounds:
        m = r["metrics"]
        if m.get("eval_success_rate") is not None:
            greedy = m.get("eval_greedy_success_rate")
            points.append(f"{int(m['env_steps']) // 1000}k {m['eval_success_rate']:.2f}"
                          + (f"/{greedy:.2f}" if greedy is not None else ""))
    return "success from rho_0 (sampled/greedy): " + (", ".join(points) or "none yet")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data_dir")
    parser.add_argument("--run", default=None, help="substring of the run ids to show (default: every Kitchen run)")
    parser.add_argument("--block", type=int, default=10000, help="env steps a row (default 10000)")
    args = parser.parse_args(argv)
    if args.block <= 0:
        parser.error(f"--block must be a positive number of env steps, got {args.block}")
    traj = trajectories(args.data_dir, env="kitchen").to_table().to_pandas()
    ev = evaluations(args.data_dir, env="kitchen").to_table().to_pandas()
    run_ids = sorted(r for r in traj["run_id"].unique() if args.run is None or args.run in r)
    if not run_ids:
        found = sorted(traj["run_id"].unique())
        print(f"no Kitchen run under {args.data_dir} matches --run {args.run!r}; Kitchen runs there: {found}",
              file=sys.stderr)
        return 2
    for run_id in run_ids:
        run_dir = Path(args.data_dir) / "runs" / run_id
        rounds = _records(run_dir, "round")
        table = block_table(traj[traj["run_id"] == run_id].copy(), ev[ev["run_id"] == run_id],
                            _records(run_dir, "collect"), rounds, args.block)
        print(f"\n### {run_id}\n")
        print(markdown(table))
        print("\n" + curve(rounds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
