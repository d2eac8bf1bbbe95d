"""Where a flow's tasks run: Prefect's thread pool (the embedded default) or a Dask
cluster through prefect-dask, either a LocalCluster of worker processes started for
the flow or an existing cluster (``dask scheduler`` + ``dask worker``) by address.

Tasks are handed a small picklable context (``tasks.context.RunContext``) and open
their store and MLflow clients in the worker, so any Dask worker can take any task.
"""

from __future__ import annotations

import os

TASK_RUNNERS = ("threads", "dask")


def check_dask_address(address: str, timeout_s: float = 5.0) -> None:
    """Fails with the address named when no Dask scheduler answers there."""
    from distributed import Client

    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"no Dask scheduler answers at --dask-address {address!r} ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else 'no answer'}); start one with "
                         "`dask scheduler` and `dask worker ADDRESS`, or leave the option out for a local cluster") from None
    client.close()


def make_task_runner(name: str = "threads", dask_address: str | None = None, dask_workers: int | None = None):
    """The task runner called ``name``; ``dask_address`` uses an existing cluster,
    otherwise ``dask_workers`` worker processes (default: one per core) on this
    machine, one thread each (a torch thread each, unless GEAR_TORCH_THREADS says)."""
    if name not in TASK_RUNNERS:
        raise ValueError(f"unknown task runner {name!r}; accepted: {', '.join(TASK_RUNNERS)}")
    if dask_workers is not None and dask_workers < 1:
        raise ValueError(f"--dask-workers must be at least 1, got {dask_workers}")
    if name == "threads":
        if dask_address or dask_workers:
            raise ValueError("--dask-address and --dask-workers need --task-runner dask")
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner()
    from prefect_dask import DaskTaskRunner

    if dask_address:
        if dask_workers:
            raise ValueError("--dask-workers starts a local cluster; an existing one (--dask-address) has its own workers")
        check_dask_address(dask_address)
        return DaskTaskRunner(address=dask_address)
    os.environ.setdefault("GEAR_TORCH_THREADS", "1")  # the worker processes share the cores
    n = dask_workers or max(1, os.cpu_count() or 1)
    return DaskTaskRunner(cluster_kwargs={"n_workers": n, "processes": True, "threads_per_worker": 1,
                                          "dashboard_address": None})
