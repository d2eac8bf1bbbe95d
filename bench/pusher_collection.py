"""Diagnosis of the Block Pusher's reset-free collection (issue 15): where the puck goes
while GEAR explores, and whether the table's edges hold it.

    .venv/bin/python bench/pusher_collection.py runs DATA_DIR/runs/s0 DATA_DIR/runs/s1 ...
    MUJOCO_GL=egl .venv/bin/python bench/pusher_collection.py random-walk --steps 20000 --seeds 0 1

``runs`` reads the trajectory shards of stored pusher runs (every round after the warm start)
and prints, per run: the forward (task) and backward goals reached during collection, the
share of stored steps that were random actions (after a stop, or with no reachable
candidate), the share of steps with the puck at the edge of its range (within
``--edge``), the share of steps that moved the puck, the share of the policy's steps whose
sub-goal asks the puck to move (more than 2 cm from where it is), the rounds in which the
puck stayed within 1 cm, and the forward episodes' nearest approach to the task goal (the
oracle distance).

``random-walk`` pushes the puck with uniformly random finger moves (GEAR's random
exploration) from the reset state, with the env's puck range and with the range shrunk
by ``--margins`` (metres, on x; the hand's range stays), and prints the share of steps the
puck spends at an edge and the longest stay there: how much the edges hold a puck that
random pushing has brought to them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs.pusher as pusher  # noqa: E402
from envs import make_env  # noqa: E402
from tasks.buffer import frame_states  # noqa: E402

PUCK = list(pusher.PUSHER_SPEC.goal_dims)  # the puck's place: the state dims the goal test reads
STATE_DIM = pusher.PUSHER_SPEC.state_dim


def puck_of(df: pd.DataFrame, prefix: str) -> np.ndarray:
    """The puck's (x, y) of each row's ``prefix`` state (obs, next_obs, subgoal)."""
    return frame_states(df, prefix, STATE_DIM)[:, PUCK]


def at_edge(puck: np.ndarray, low: np.ndarray, high: np.ndarray, tol: float) -> np.ndarray:
    return ((puck - low) < tol).any(axis=-1) | ((high - puck) < tol).any(axis=-1)


def collection_summary(run_dir: Path, edge_tol: float) -> dict:
    shards = sorted((run_dir / "trajectories").glob("shard-*.parquet"))
    frames = [pd.read_parquet(p) for p in shards]
    rounds = [f for f in frames if int(f["shard_id"].iloc[0]) > 0]  # round 0: the warm start
    if not rounds:
        raise SystemExit(f"{run_dir}: no shard after the warm start")
    d = pd.concat(rounds, ignore_index=True)
    forward = d["direction"].to_numpy() == 0
    puck = puck_of(d, "obs")
    policy_steps = ~d["random_exploration"].to_numpy()
    asks_move = np.abs(puck_of(d, "subgoal") - puck).max(axis=1) > 0.02
    moved = np.abs(puck_of(d, "next_obs") - puck).max(axis=1) > 1e-4
    still = sum(1 for f in rounds if np.ptp(puck_of(f, "obs"), axis=0).max() < 0.01)
    success = d["is_success"].to_numpy()
    return {
        "run": run_dir.name, "rounds": len(rounds), "stored": len(d),
        "forward_reached": int(success[forward].sum()), "backward_reached": int(success[~forward].sum()),
        "random": float((~policy_steps).mean()),
        "edge": float(at_edge(puck, pusher.PUCK_LOW, pusher.PUCK_HIGH, edge_tol).mean()),
        "moved": float(moved.mean()),
        "asks_move": float(asks_move[policy_steps].mean()) if policy_steps.any() else float("nan"),
        "still_rounds": still,
        "forward_min_distance": float(d["oracle_distance"].to_numpy()[forward].min()) if forward.any() else float("nan"),
    }


def random_walk(margin: float, steps: int, seed: int, edge_tol: float) -> tuple[float, int]:
    """Share of steps with the puck at an edge and the longest stay there (steps), the puck's x
    range shrunk by ``margin`` on both sides."""
    saved = pusher.PUCK_LOW, pusher.PUCK_HIGH
    low, high = saved[0] + np.array([margin, 0.0]), saved[1] - np.array([margin, 0.0])
    pusher.PUCK_LOW, pusher.PUCK_HIGH = low, high  # the env's clips read these
    try:
        env = make_env("pusher")
        env.reset(seed=seed)
        env.model.jnt_range[env.model.joint("puck_x").id] = [low[0], high[0]]
        rng = np.random.default_rng(seed)
        edge_steps = stay = longest = 0
        for _ in range(steps):
            env.step(int(rng.integers(env.spec_.n_actions)))
            if at_edge(env.state[PUCK], low, high, edge_tol):
                edge_steps += 1
                stay += 1
                longest = max(longest, stay)
            else:
                stay = 0
    finally:
        pusher.PUCK_LOW, pusher.PUCK_HIGH = saved
    return edge_steps / steps, longest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("runs", help="what the collection of stored pusher runs did")
    r.add_argument("runs", nargs="+", type=Path, help="run folders (<data-dir>/runs/<run-id>)")
    w = sub.add_parser("random-walk", help="random pushing and the puck range's edges")
    w.add_argument("--steps", type=int, default=20000)
    w.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    w.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.03])
    for p in (r, w):
        p.add_argument("--edge", type=float, default=0.006, help="within this of a range limit counts as at the edge (m)")
    args = ap.parse_args(argv)
    if args.cmd == "runs":
        print("| run | rounds | forward / backward goals reached | random steps | puck at an edge | steps moving the puck "
              "| policy steps asking the puck to move | rounds the puck stayed within 1 cm | forward: nearest to the goal |")
        print("|---" * 9 + "|")
        for run_dir in args.runs:
            s = collection_summary(run_dir, args.edge)
            print(f"| {s['run']} | {s['rounds']} | {s['forward_reached']} / {s['backward_reached']} | {s['random']:.2f} | "
                  f"{s['edge']:.2f} | {s['moved']:.3f} | {s['asks_move']:.2f} | {s['still_rounds']} | "
                  f"{s['forward_min_distance']:.2f} |", flush=True)
        return 0
    print(f"| puck x range | {' | '.join(f'seed {s}: at an edge, longest stay' for s in args.seeds)} |")
    print("|---" * (1 + len(args.seeds)) + "|")
    for margin in args.margins:
        cells = [random_walk(margin, args.steps, s, args.edge) for s in args.seeds]
        lo, hi = pusher.PUCK_LOW[0] + margin, pusher.PUCK_HIGH[0] - margin
        print(f"| [{lo:.3f}, {hi:.3f}] | " + " | ".join(f"{f:.2f}, {n} steps" for f, n in cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
