"""Progress of a run, for whoever listens in this process (the CLI's progress bar).

Events: ``steps`` (a collector's env steps so far in its round, reported every few
dozen steps by ``collect``), ``phase`` (what the round is doing: collecting, training,
evaluating) and ``round`` (a round finished, with its metrics). Tasks that run in
other processes (Dask workers) have no listener: their rounds report ``phase`` and
``round`` events from the flow only. A flow run from a deployment has no listener and
only logs."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable


@dataclass(frozen=True)
class ProgressEvent:
    kind: str  # "steps", "phase" or "round"
    run_id: str
    round_index: int
    n_rounds: int | None = None
    collector: int = 0
    env_steps: int | None = None  # steps: all collectors' steps before this round + this collector's so far
    round_base_steps: int | None = None  # steps: env steps before this round
    phase: str | None = None
    metrics: dict = field(default_factory=dict)


Listener = Callable[[ProgressEvent], None]
_listeners: list[Listener] = []
_lock = threading.Lock()


def add_listener(fn: Listener) -> None:
    with _lock:
        _listeners.append(fn)


def remove_listener(fn: Listener) -> None:
    with _lock:
        if fn in _listeners:
            _listeners.remove(fn)


def has_listeners() -> bool:
    return bool(_listeners)


def report(event: ProgressEvent) -> None:
    for fn in list(_listeners):
        fn(event)


def report_progress(run_id: str, round_index: int, n_rounds: int, metrics: dict) -> None:
    """A round finished."""
    report(ProgressEvent("round", run_id, round_index, n_rounds=n_rounds, metrics=dict(metrics)))


def report_phase(run_id: str, round_index: int, phase: str) -> None:
    report(ProgressEvent("phase", run_id, round_index, phase=phase))


def step_reporter(run_id: str, round_index: int, collector: int, base_steps: int) -> Callable[[int], None] | None:
    """A callback for the exploration loop (``on_step(steps so far)``), or None when
    nobody listens in this process."""
    if not _listeners:
        return None

    def on_step(steps: int) -> None:
        report(ProgressEvent("steps", run_id, round_index, collector=collector, round_base_steps=base_steps,
                             env_steps=steps))
    return on_step
