"""Reading the trajectory buffer and building trajectory shards (frames <-> arrays)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from infra.shards import RunStore, state_columns


@dataclass(frozen=True)
class Buffer:
    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    stream_ids: np.ndarray
    teleop: np.ndarray  # the step was teleoperated (a warm-start demo)

    def __len__(self) -> int:
        return len(self.actions)


def shard_frame(run_id: str, shard_id: int, out: dict[str, np.ndarray], state_dim: int) -> pd.DataFrame:
    """One row a stored step; column layout documented in the README."""
    n = len(out["action"])
    cols: dict[str, object] = {
        "run_id": np.full(n, run_id, dtype=object),
        "shard_id": np.full(n, shard_id, dtype=np.int64),
        "episode": out["episode"],
        "step": out["step"],
        "row": np.arange(n, dtype=np.int64),
    }
    for prefix, key in (("obs", "state"), ("next_obs", "next_state"), ("goal", "goal"), ("subgoal", "subgoal")):
        for k, name in enumerate(state_columns(prefix, state_dim)):
            cols[name] = out[key][:, k]
    cols.update({
        "action": out["action"],
        "direction": out["direction"],
        "random_exploration": out["random"],
        "teleop": out["teleop"],
        "oracle_distance": out["oracle_distance"],
        "is_success": out["success"],
    })
    return pd.DataFrame(cols)


def frame_states(df: pd.DataFrame, prefix: str, state_dim: int) -> np.ndarray:
    return df[state_columns(prefix, state_dim)].to_numpy(dtype=np.float64)


def load_buffer(store: RunStore, state_dim: int, upto_shard: int | None = None, max_rows: int = 250_000,
                keep_demos: bool = False) -> Buffer:
    """The most recent shards (up to ``upto_shard``), at most ``max_rows`` rows; with
    ``keep_demos`` (a run warm-started with demos) the warm start's teleoperated demos
    always, as a stream of their own once the rest of their shard has aged out (the
    one case that reads shard 0 again)."""
    ids = [i for i in store.shard_ids() if upto_shard is None or i <= upto_shard]
    frames, rows = [], 0
    for i in reversed(ids):
        df = store.read_shard(i)
        frames.append(df)
        rows += len(df)
        if rows >= max_rows:
            break
    if not frames:
        empty = np.zeros((0, state_dim))
        return Buffer(empty, np.zeros(0, dtype=np.int64), empty, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool))
    df = pd.concat(frames[::-1], ignore_index=True).tail(max_rows)
    shard0_read = len(frames) == len(ids)
    if keep_demos and (not shard0_read or len(df) < rows):  # some of shard 0 aged out
        oldest = frames[-1] if shard0_read else store.read_shard(ids[0])
        demos = oldest[_teleop_mask(oldest)]
        if len(demos):  # some of the warm start aged out: its demos stay, as their own stream
            rest = df[~((df["shard_id"] == ids[0]).to_numpy() & _teleop_mask(df))]
            df = pd.concat([demos.assign(shard_id=-1), rest], ignore_index=True)
    return Buffer(
        states=frame_states(df, "obs", state_dim),
        actions=df["action"].to_numpy(dtype=np.int64),
        next_states=frame_states(df, "next_obs", state_dim),
        stream_ids=df["shard_id"].to_numpy(dtype=np.int64),
        teleop=_teleop_mask(df),
    )


def _teleop_mask(df: pd.DataFrame) -> np.ndarray:
    """Rows that were teleoperated; shards written before the column have none (NaN
    once concatenated with newer ones): not teleoperated."""
    if "teleop" not in df.columns:
        return np.zeros(len(df), dtype=bool)
    return df["teleop"].fillna(False).to_numpy(dtype=bool)
