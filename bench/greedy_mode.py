"""Benchmark and diagnosis of the policy's mode (issue 15): sampled vs greedy success of
every policy checkpoint of stored runs, with Wilson 95% intervals, the stability check
(after the first checkpoint at >= 0.9, is any later one below 0.8?) and, for the greedy
rollouts that fail, why they fail.

    GEAR_TORCH_THREADS=1 .venv/bin/python bench/greedy_mode.py /tmp/gm/base_s0/runs/base_s0 --episodes 100
    GEAR_TORCH_THREADS=1 .venv/bin/python bench/greedy_mode.py RUN_DIR ... --every 5 --diagnose
    GEAR_TORCH_THREADS=1 .venv/bin/python bench/greedy_mode.py RUN_DIR --from-round 28 --every 2 --modes sampled

RUN_DIR is a run's folder in a local data dir (``<data-dir>/runs/<run-id>``, holding
``checkpoints/policy-NNNNNN.pt`` and ``run.json``). Every checkpoint is rolled out from
rho_0 with ``gear_core.evaluation.evaluate_policy`` (the task goal commanded, the env's
evaluation horizon), sampled at ``--temperature`` (1.0: the run's reported
``eval_success_rate``), greedy, and greedy with a memory of the moves tried (the run's
``eval_memory_success_rate``); the same seed for every checkpoint.

``--from-round R`` takes only the checkpoints of round R and later (a run's checkpoints after
its first 0.9, say, evaluated again to +-0.1); ``--modes`` picks which of the three to roll out.

``--centre-start`` also rolls the policy out from exactly the centre of rho_0 (the
backward goal, on the 0.05 grid the collection's states lie on), without rho_0's noise.

``--diagnose`` rolls the greedy policy out again, keeping the trajectories, and sorts
each failed episode by how it ends: ``stuck`` (its last step did not move the robot: the
argmax action at the final state is blocked, e.g. a push straight into a wall, or the
no-op), ``cycle`` (the robot moves, but revisits the states of its last 20 steps: a loop of
period >= 2), ``wander`` (neither).

``--endings`` rolls the sampled policy out again (the reported rate's mode) and counts
where its failed episodes end: the final state's goal dimensions (the env's
``goal_dims``: the puck on the pusher) rounded to ``--cell`` (0.05), the most common
first, e.g. pucks parked between the pusher's walls.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from envs import make_env  # noqa: E402
from gear_core.evaluation import evaluate_policy, wilson_interval  # noqa: E402
from infra.checkpoints import policy_from_bytes  # noqa: E402


MODES = ("sampled", "greedy", "memory")


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    out = []
    for p in (run_dir / "checkpoints").glob("policy-*.pt"):
        m = re.search(r"policy-(\d+)\.pt$", p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def run_config(run_dir: Path) -> dict:
    meta = json.loads((run_dir / "run.json").read_text())
    return meta.get("config", meta)


def steps_through_round(cfg: dict, r: int) -> int:
    n = cfg.get("collectors", 1)
    warm = n * cfg["warmup_steps"]
    return warm + min(r * n * cfg["round_steps"], max(cfg["steps"] - warm, 0))


def stability(rates: list[float], first: float = 0.9, floor: float = 0.8) -> dict:
    """The issue's criterion: after the first checkpoint at >= ``first``, none below ``floor``."""
    hit = next((i for i, r in enumerate(rates) if r >= first), None)
    if hit is None:
        return {"reached": False, "first_index": None, "min_after": float("nan"), "ok": False}
    after = rates[hit:]
    return {"reached": True, "first_index": hit, "min_after": min(after), "ok": min(after) >= floor}


def classify_failures(env_name: str, policy, episodes: int, rng: np.random.Generator,
                      temperature: float = 0.0, cell_side: float = 0.05) -> dict:
    """Rollouts from rho_0 (greedy by default) with their trajectories; failures sorted by
    how they end, and counted by the cell (of side ``cell_side``) their goal dimensions end in."""
    envs = [make_env(env_name) for _ in range(episodes)]
    spec = envs[0].spec_
    goal = envs[0].forward_goal
    starts = envs[0].sample_rho0(rng, episodes)
    for env, s0 in zip(envs, starts):
        env.reset(seed=int(rng.integers(2**31)), options={"state": s0, "goal": goal})
    trajs = [[env.state.copy()] for env in envs]
    acts: list[list[int]] = [[] for _ in envs]
    active = np.ones(episodes, dtype=bool)
    for _ in range(spec.eval_horizon):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        states = np.stack([envs[i].state for i in idx])
        actions = policy.act(states, np.broadcast_to(goal, states.shape), rng, temperature=temperature)
        for i, a in zip(idx, actions):
            _, _, _, _, info = envs[i].step(int(a))
            trajs[i].append(envs[i].state.copy())
            acts[i].append(int(a))
            if info["is_success"]:
                active[i] = False
    kinds = {"success": 0, "stuck": 0, "cycle": 0, "wander": 0}
    stuck_actions: dict[str, int] = {}
    stuck_cells: dict[tuple, int] = {}
    names = getattr(spec, "action_names", None) or tuple(str(a) for a in range(spec.n_actions))
    dims = list(spec.goal_dims) if spec.goal_dims else list(range(len(goal)))
    endings: dict[str, int] = {}
    for i in range(episodes):
        if not active[i]:
            kinds["success"] += 1
            continue
        tr = np.asarray(trajs[i])
        end = str(tuple(round(float(x), 3) for x in np.round(tr[-1][dims] / cell_side) * cell_side))
        endings[end] = endings.get(end, 0) + 1
        if np.linalg.norm(tr[-1] - tr[-2]) <= 1e-9:
            kinds["stuck"] += 1
            name = names[acts[i][-1]]
            stuck_actions[name] = stuck_actions.get(name, 0) + 1
            cell = str(tuple(float(x) for x in np.round(tr[-1][:2], 2)))
            stuck_cells[cell] = stuck_cells.get(cell, 0) + 1
        elif len(np.unique(np.round(tr[-20:], 6), axis=0)) < len(tr[-20:]):
            kinds["cycle"] += 1
        else:
            kinds["wander"] += 1
    return {"kinds": kinds, "stuck_actions": stuck_actions,
            "stuck_cells": dict(sorted(stuck_cells.items(), key=lambda kv: -kv[1])[:5]),
            "endings": dict(sorted(endings.items(), key=lambda kv: -kv[1])[:5])}


def success_from(env_name: str, policy, start: np.ndarray, episodes: int, temperature: float,
                 rng: np.random.Generator) -> int:
    """Successes of ``episodes`` rollouts that all start exactly at ``start`` (the centre of
    rho_0, a state of the collection's grid) instead of rho_0 samples: the policy on the
    states it was trained on, without the evaluation's start noise."""
    envs = [make_env(env_name) for _ in range(episodes)]
    goal = envs[0].forward_goal
    for env in envs:
        env.reset(seed=int(rng.integers(2**31)), options={"state": np.asarray(start, dtype=np.float64), "goal": goal})
    active = np.ones(episodes, dtype=bool)
    for _ in range(envs[0].spec_.eval_horizon):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        states = np.stack([envs[i].state for i in idx])
        for i, a in zip(idx, policy.act(states, np.broadcast_to(goal, states.shape), rng, temperature=temperature)):
            if envs[i].step(int(a))[4]["is_success"]:
                active[i] = False
    return int((~active).sum())


def fmt(successes: int, n: int) -> str:
    lo, hi = wilson_interval(successes, n)
    return f"{successes / n:.2f} [{lo:.2f}, {hi:.2f}]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (<data-dir>/runs/<run-id>)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--temperature", type=float, default=1.0, help="the sampled evaluation's temperature")
    ap.add_argument("--every", type=int, default=1, help="evaluate every n-th checkpoint (and the last)")
    ap.add_argument("--from-round", type=int, default=0,
                    help="only the checkpoints of this round and later (e.g. from a run's first >= 0.9)")
    ap.add_argument("--modes", default="sampled,greedy,memory",
                    help="comma-separated rollout modes among sampled, greedy, memory")
    ap.add_argument("--diagnose", action="store_true", help="sort the greedy failures by how they end")
    ap.add_argument("--endings", action="store_true",
                    help="count where the sampled policy's failed episodes end (goal dimensions, rounded to --cell)")
    ap.add_argument("--cell", type=float, default=0.05, help="the cell side --endings rounds to")
    ap.add_argument("--centre-start", action="store_true",
                    help="also roll out from exactly the centre of rho_0 (no start noise), sampled and greedy")
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--json", type=Path, help="write the rows here too")
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        ap.error(f"--modes {args.modes!r}: give one or more of {', '.join(MODES)}, comma-separated")
    torch.set_num_threads(int(os.environ.get("GEAR_TORCH_THREADS", "1")))
    all_rows = []
    summary = []
    for run_dir in args.runs:
        cfg = run_config(run_dir)
        env_name = cfg["env"]
        cks = [c for c in checkpoints(run_dir) if c[0] >= args.from_round]
        if not cks:
            print(f"{run_dir}: no policy checkpoint at round >= {args.from_round}", file=sys.stderr)
            return 2
        chosen = [c for i, c in enumerate(cks) if i % args.every == 0 or i == len(cks) - 1]
        print(f"\n## {run_dir}  (env {env_name}, seed {cfg.get('seed')}, {args.episodes} episodes from rho_0)\n")
        titles = {"sampled": f"sampled T={args.temperature:g}", "greedy": "greedy",
                  "memory": "greedy with memory"}
        head = "| round | env steps |" + "".join(f" {titles[m]} [95% CI] |" for m in modes)
        if args.centre_start:
            head += " from the rho_0 centre: sampled / greedy |"
        if args.diagnose:
            head += " greedy failures: stuck / cycle / wander | stuck on (action: n) | stuck at (state: n) |"
        if args.endings:
            head += " sampled failures end at (goal dims: n) |"
        print(head)
        print("|---" * (head.count("|") - 1) + "|")
        rows = []
        for r, path in chosen:
            policy, _ = policy_from_bytes(path.read_bytes())
            make = lambda: make_env(env_name)  # noqa: E731
            res = {}
            for mode in modes:
                temp, memory = (args.temperature, False) if mode == "sampled" else (0.0, mode == "memory")
                rng = np.random.default_rng(args.seed)
                res[mode] = int(evaluate_policy(make, policy, args.episodes, rng, temperature=temp,
                                                memory=memory).success.sum())
            row = {"run": str(run_dir), "seed": cfg.get("seed"), "round": r, "env_steps": steps_through_round(cfg, r),
                   **{mode: res[mode] / args.episodes for mode in res}, "episodes": args.episodes}
            line = f"| {r} | {row['env_steps']} |" + "".join(f" {fmt(res[m], args.episodes)} |" for m in modes)
            if args.centre_start:
                centre = make_env(env_name).backward_goal
                c = [success_from(env_name, policy, centre, args.episodes, t, np.random.default_rng(args.seed))
                     for t in (args.temperature, 0.0)]
                row["centre_sampled"], row["centre_greedy"] = c[0] / args.episodes, c[1] / args.episodes
                line += f" {c[0] / args.episodes:.2f} / {c[1] / args.episodes:.2f} |"
            if args.diagnose:
                d = classify_failures(env_name, policy, args.episodes, np.random.default_rng(args.seed))
                k = d["kinds"]
                row["diagnosis"] = d
                acts = ", ".join(f"{a}: {n}" for a, n in sorted(d["stuck_actions"].items(), key=lambda kv: -kv[1]))
                cells = ", ".join(f"{c}: {n}" for c, n in d["stuck_cells"].items())
                line += f" {k['stuck']} / {k['cycle']} / {k['wander']} | {acts} | {cells} |"
            if args.endings:
                d = classify_failures(env_name, policy, args.episodes, np.random.default_rng(args.seed),
                                      temperature=args.temperature, cell_side=args.cell)
                row["sampled_endings"] = d["endings"]
                line += " " + (", ".join(f"{c}: {n}" for c, n in d["endings"].items()) or "-") + " |"
            print(line, flush=True)
            rows.append(row)
        for mode in modes:
            st = stability([x[mode] for x in rows])
            first = rows[st["first_index"]]["env_steps"] if st["reached"] else None
            summary.append((str(run_dir), cfg.get("seed"), mode, st, first, rows[-1][mode]))
        all_rows.extend(rows)
    print("\n| run | seed | mode | final | first >= 0.9 at (env steps) | min after it | stable (no later < 0.8) |")
    print("|---|---|---|---|---|---|---|")
    for run, seed, mode, st, first, final in summary:
        print(f"| {Path(run).name} | {seed} | {mode} | {final:.2f} | {first if first is not None else 'never'} | "
              f"{st['min_after']:.2f} | {'yes' if st['ok'] else 'NO'} |")
    if args.json:
        args.json.write_text(json.dumps({"rows": all_rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
