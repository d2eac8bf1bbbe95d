"""Reading the trajectory buffer and building trajectory shards and evaluation
rollout files (frames <-> arrays)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from gear_core.evaluation import EvaluationResult
from infra.shards import RunStore, ShardKey, state_columns


@dataclass(frozen=True)
class Buffer:
    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    stream_ids: np.ndarray
    teleop: np.ndarray  # the step was teleoperated (a warm-start demo)
    episodes: np.ndarray  # the collector's episode (one commanded goal) of each row

    def __len__(self) -> int:
        return len(self.actions)


STREAM_STRIDE = 1000  # stream id = round * STREAM_STRIDE + collector (warm-start demos kept apart: round -1)


def shard_frame(run_id: str, key: ShardKey, out: dict[str, np.ndarray], state_dim: int,
                policy_round: int = -1) -> pd.DataFrame:
    """One row a stored step; column layout documented in the README. ``policy_round``:
    the round whose checkpoints the collector acted with (-1: none, the warm start)."""
    n = len(out["action"])
    cols: dict[str, object] = {
        "run_id": np.full(n, run_id, dtype=object),
        "shard_id": np.full(n, key.round, dtype=np.int64),
        "collector": np.full(n, key.collector, dtype=np.int64),
        "episode": out["episode"],
        "step": out["step"],
        "row": np.arange(n, dtype=np.int64),
    }
    for prefix, name_key in (("obs", "state"), ("next_obs", "next_state"), ("goal", "goal"), ("subgoal", "subgoal")):
        for k, name in enumerate(state_columns(prefix, state_dim)):
            cols[name] = out[name_key][:, k]
    cols.update({
        "action": out["action"],
        "direction": out["direction"],
        "random_exploration": out["random"],
        "teleop": out["teleop"],
        "oracle_distance": out["oracle_distance"],
        "is_success": out["success"],
        "policy_round": np.full(n, policy_round, dtype=np.int64),
    })
    return pd.DataFrame(cols)


def evaluation_frame(run_id: str, round_index: int, env_steps: int, results: dict[str, EvaluationResult]) -> pd.DataFrame:
    """One row a visited state of every rollout of ``results`` (mode -> result, e.g.
    ``{"sampled": ..., "greedy": ...}``): the state after ``t`` actions, the goal, the
    action taken there (null in the last state), its oracle distance and success."""
    frames = []
    for mode, result in results.items():
        for e, states in enumerate(result.trajectories):
            n, d = states.shape
            cols: dict[str, object] = {
                "run_id": np.full(n, run_id, dtype=object),
                "round": np.full(n, round_index, dtype=np.int64),
                "env_steps": np.full(n, env_steps, dtype=np.int64),
                "mode": np.full(n, mode, dtype=object),
                "episode": np.full(n, e, dtype=np.int64),
                "t": np.arange(n, dtype=np.int64),
            }
            for k, name in enumerate(state_columns("obs", d)):
                cols[name] = states[:, k]
            for k, name in enumerate(state_columns("goal", d)):
                cols[name] = np.full(n, result.goal[k], dtype=np.float64)
            cols["action"] = pd.array(list(result.actions[e]) + [None], dtype="Int64")
            cols["oracle_distance"] = result.distances[e]
            cols["is_success"] = result.reached[e]
            frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)


def frame_states(df: pd.DataFrame, prefix: str, state_dim: int) -> np.ndarray:
    return df[state_columns(prefix, state_dim)].to_numpy(dtype=np.float64)


def frame_collectors(df: pd.DataFrame) -> np.ndarray:
    """The collector of each row; shards from before collectors existed are collector 0."""
    if "collector" not in df.columns:
        return np.zeros(len(df), dtype=np.int64)
    return df["collector"].fillna(0).to_numpy(dtype=np.int64)


def stream_ids(df: pd.DataFrame) -> np.ndarray:
    """Relabelling stream of each row: one stream per (round, collector), so hindsight
    goals, density windows and stops never cross from one robot to another."""
    return df["shard_id"].to_numpy(dtype=np.int64) * STREAM_STRIDE + frame_collectors(df)


def load_buffer(store: RunStore, state_dim: int, upto_round: int | None = None, max_rows: int = 250_000,
                keep_demos: bool = False) -> Buffer:
    """The most recent shards of every collector (rounds up to ``upto_round``), at most
    ``max_rows`` rows; with ``keep_demos`` (a run warm-started with demos) the warm
    start's teleoperated demos always, as streams of their own once the rest of their
    shard has aged out."""
    keys = [k for k in store.shards() if upto_round is None or k.round <= upto_round]
    frames, rows = [], 0
    for key in reversed(keys):
        df = store.read_shard(key)
        frames.append(df)
        rows += len(df)
        if rows >= max_rows:
            break
    if not frames:
        empty = np.zeros((0, state_dim))
        none = np.zeros(0, dtype=np.int64)
        return Buffer(empty, none, empty, none, np.zeros(0, dtype=bool), none)
    df = pd.concat(frames[::-1], ignore_index=True).tail(max_rows)
    if keep_demos:
        df = _with_aged_out_demos(store, df, [k for k in keys if k.round == keys[0].round])
    return Buffer(
        states=frame_states(df, "obs", state_dim),
        actions=df["action"].to_numpy(dtype=np.int64),
        next_states=frame_states(df, "next_obs", state_dim),
        stream_ids=stream_ids(df),
        teleop=_teleop_mask(df),
        episodes=df["episode"].to_numpy(dtype=np.int64) if "episode" in df.columns else np.zeros(len(df), dtype=np.int64),
    )


def _with_aged_out_demos(store: RunStore, df: pd.DataFrame, warm_keys: list[ShardKey]) -> pd.DataFrame:
    """``df`` with the teleoperated rows of each warm-start shard that has (partly)
    aged out of it put back in front, as a stream of their own (round -1)."""
    rounds, collectors, teleop = df["shard_id"].to_numpy(), frame_collectors(df), _teleop_mask(df)
    demo_frames = []
    for key in warm_keys:
        full = store.read_shard(key)
        in_df = (rounds == key.round) & (collectors == key.collector)
        demos = full[_teleop_mask(full)]
        if in_df.sum() < len(full) and len(demos):
            demo_frames.append(demos.assign(shard_id=-1))
            keep = ~(in_df & teleop)
            df, rounds, collectors, teleop = df[keep], rounds[keep], collectors[keep], teleop[keep]
    return pd.concat(demo_frames + [df], ignore_index=True) if demo_frames else df


def _teleop_mask(df: pd.DataFrame) -> np.ndarray:
    """Rows that were teleoperated; shards written before the column have none (NaN
    once concatenated with newer ones): not teleoperated."""
    if "teleop" not in df.columns:
        return np.zeros(len(df), dtype=bool)
    return df["teleop"].fillna(False).to_numpy(dtype=bool)
