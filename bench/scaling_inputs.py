"""Benchmark: the unit costs behind bench/SCALING.md's model of many collectors.

    .venv/bin/python bench/scaling_inputs.py [--shards 512] [--repeats 5]

Measures, median of ``--repeats``:
- shard write (a 1,000-row Four Rooms shard, zstd Parquet) and listing of a run's
  trajectories folder holding ``--shards`` shards, on a local folder and on S3 (moto's
  server on 127.0.0.1: a real S3 API, not AWS's latency);
- one round's MLflow ``log_batch`` (40 metrics) on the embedded SQLite store and through
  a tracking server (``mlflow server`` on 127.0.0.1 over SQLite);
- the learner: seconds for one ``train_policy`` round of the default config (300 updates
  of batch 256, one torch thread) on a 250k-row buffer, i.e. updates per second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def shard_frame(rows: int = 1000) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    cols = {"run_id": ["bench"] * rows, "shard_id": np.zeros(rows, dtype=np.int64), "collector": 0,
            "episode": np.arange(rows) // 100, "step": np.arange(rows) % 100, "row": np.arange(rows)}
    for p in ("obs", "next_obs", "goal", "subgoal"):
        for k in range(2):
            cols[f"{p}_{k}"] = rng.uniform(-0.6, 0.6, rows)
    cols |= {"action": rng.integers(0, 9, rows), "direction": rng.integers(0, 2, rows),
             "random_exploration": rng.random(rows) < 0.3, "teleop": False, "oracle_distance": rng.random(rows),
             "is_success": False, "policy_round": 0}
    return pd.DataFrame(cols)


def storage_costs(store, label: str, n_shards: int, repeats: int) -> dict:
    from infra.shards import RunStore, ShardKey

    run = RunStore(store, "bench")
    df = shard_frame()
    t0 = time.perf_counter()
    for i in range(n_shards):
        run.write_shard(ShardKey(i // 8, i % 8), df)
    write = (time.perf_counter() - t0) / n_shards
    listing = median_time(lambda: RunStore(store, "bench").shards(), repeats)
    return {"store": label, "shard_write_s": write, f"list_{n_shards}_shards_s": listing}


def mlflow_costs(uri: str, label: str, repeats: int) -> dict:
    from infra.tracking import client_for, log_metrics

    client = client_for(uri)
    exp = client.create_experiment(f"bench-{time.time_ns()}")
    run = client.create_run(exp).info.run_id
    step = iter(range(10_000))
    metrics = {f"metric_{k}": float(k) for k in range(40)}
    return {"tracking": label, "log_batch_40_s": median_time(lambda: log_metrics(client, run, metrics, next(step)),
                                                            repeats * 4)}


def learner_cost(repeats: int) -> dict:
    import torch

    from envs import env_spec
    from gear_core.config import PolicyConfig
    from gear_core.policy import GoalPolicy, train_policy

    torch.set_num_threads(1)
    spec, cfg = env_spec("four_rooms"), PolicyConfig()
    policy = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, 0, **spec.network_layout)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(0)
    n = 250_000
    states = rng.uniform(-0.6, 0.6, (n, 2))
    next_states = np.clip(states + rng.normal(0, 0.05, (n, 2)), -0.6, 0.6)
    actions = rng.integers(0, 9, n)
    streams = np.arange(n) // 1000
    seconds = median_time(lambda: train_policy(policy, opt, states, actions, next_states, streams, cfg, rng),
                          max(1, repeats // 2))
    return {"train_policy_round_s": seconds, "updates_per_s": cfg.updates_per_round / seconds,
            "samples_per_s": cfg.updates_per_round * cfg.batch_size / seconds}


def main() -> int:
    from flows.cli import set_quiet_defaults
    from gear_testing.s3_server import moto_s3_server, s3_store
    from infra.blob_store import LocalBlobStore
    from infra.tracking_server import local_tracking_server

    set_quiet_defaults()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        rows.append(storage_costs(LocalBlobStore(tmp), "local folder", args.shards, args.repeats))
    with moto_s3_server() as endpoint:
        rows.append(storage_costs(s3_store(endpoint), "S3 (moto server, loopback)", args.shards, args.repeats))
    with tempfile.TemporaryDirectory() as tmp:
        rows.append(mlflow_costs(f"sqlite:///{tmp}/mlflow.db", "SQLite file", args.repeats))
        with local_tracking_server(f"sqlite:///{tmp}/server.db", Path(tmp, "artifacts").as_uri()) as uri:
            rows.append(mlflow_costs(uri, "tracking server (loopback)", args.repeats))
    rows.append(learner_cost(args.repeats))
    for row in rows:
        print(" | ".join(f"{k}: {v:.4f}" if isinstance(v, float) else f"{k}: {v}" for k, v in row.items()))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("GEAR_TORCH_THREADS", "1")
    sys.exit(main())
