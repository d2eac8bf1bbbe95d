"""What every task is handed: where the run lives. Everything else a task needs it
reads from storage (shards, labels, checkpoints) and MLflow, so a task can run in
another process, on another machine, or after a restart.

The context is small and picklable: it pickles as its fields only (paths, ids, the
config), and the store and MLflow clients it opens are opened lazily, in the process
that uses them (a boto3 client cannot be pickled, so a Dask worker opens its own)."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from functools import cached_property

import torch

from envs import EnvSpec, env_spec, make_env
from gear_core.config import RunConfig
from infra.blob_store import open_store
from infra.shards import RunStore
from infra.tracking import client_for


@dataclass(frozen=True)
class RunContext:
    config: RunConfig
    data_dir: str
    run_id: str
    tracking_uri: str
    mlflow_run_id: str
    s3_endpoint_url: str | None = None

    def __getstate__(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    @cached_property
    def store(self) -> RunStore:
        return RunStore(open_store(self.data_dir, endpoint_url=self.s3_endpoint_url), self.run_id)

    @cached_property
    def mlflow(self):
        return client_for(self.tracking_uri)

    def make_env(self):
        return make_env(self.config.env, self.config.oracle)

    @property
    def spec(self) -> EnvSpec:
        """The env's static facts (without building the env)."""
        return env_spec(self.config.env)

    def seed_for(self, purpose: str, round_index: int, collector: int = 0) -> int:
        """A distinct, reproducible seed for each (purpose, round, collector) of the run
        (collector 0 draws the seeds a single-robot run always drew)."""
        if collector:
            purpose = f"{purpose}-c{collector}"
        tag = sum((i + 1) * ord(c) for i, c in enumerate(purpose))
        return (self.config.seed * 1_000_003 + round_index * 7919 + tag) % (2**31 - 1)


def configure_torch() -> None:
    """Torch threads: as many as the machine's cores (GEAR_TORCH_THREADS overrides).
    Set in every task, unconditionally: a worker thread's own OpenMP count can read as
    the wanted one while MKL's process-wide count is another (the entry points also
    export OMP_NUM_THREADS, MKL_NUM_THREADS and MKL_DYNAMIC=FALSE before torch loads,
    so that no thread computes with another count)."""
    torch.set_num_threads(int(os.environ.get("GEAR_TORCH_THREADS", "0") or 0) or max(1, os.cpu_count() or 1))
