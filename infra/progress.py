"""Progress of a run, for whoever listens (the CLI's progress bar); a flow run from a
deployment has no listener and only logs."""

from __future__ import annotations

from typing import Callable

Listener = Callable[[str, int, int, dict], None]
_listeners: list[Listener] = []


def add_listener(fn: Listener) -> None:
    _listeners.append(fn)


def remove_listener(fn: Listener) -> None:
    if fn in _listeners:
        _listeners.remove(fn)


def report_progress(run_id: str, round_index: int, n_rounds: int, metrics: dict) -> None:
    for fn in list(_listeners):
        fn(run_id, round_index, n_rounds, metrics)
