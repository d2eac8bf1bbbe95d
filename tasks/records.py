"""What a finished task measured, kept beside its output.

A task writes its metrics as a record just before its output (checkpoint or shard),
so whenever the output exists its metrics exist too. A task that finds its output on
resume returns the recorded metrics instead of nothing, and the round logs exactly
what an uninterrupted run logs."""

from __future__ import annotations

from infra.shards import RunStore


def record_name(task: str, round_index: int, collector: int | None = None) -> str:
    name = f"{task}-{int(round_index):06d}"
    return name if collector is None else f"{name}-c{int(collector):03d}"


def recorded_metrics(store: RunStore, name: str) -> dict[str, float]:
    """The metrics a finished task recorded (none for outputs written before records existed)."""
    return dict((store.read_record(name) or {}).get("metrics", {}))


def write_metrics_record(store: RunStore, name: str, metrics: dict, **extra) -> dict[str, float]:
    metrics = {k: float(v) for k, v in metrics.items()}
    store.write_record(name, {"metrics": metrics, **extra})
    return metrics
