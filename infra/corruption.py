"""A stored file that cannot be read: named, with what to do about it.

Every reader of a run's files (run.json, trajectory and label shards, comparison
requests, checkpoints, task and round records) turns a decoding failure into a
``CorruptFileError``: one line that names the file, what went wrong, and how to go on.
It is a ``ValueError``, so the CLI prints it as ``gear: error: ...`` without a traceback,
and the tasks do not retry it (reading the same bytes again gives the same error).
"""

from __future__ import annotations


class CorruptFileError(ValueError):
    """``path`` (store URL + key) could not be decoded as ``what``."""

    def __init__(self, what: str, path: str, cause: BaseException, hint: str) -> None:
        reason = str(cause).splitlines()[0] if str(cause) else ""
        reason = reason[:160] + ("..." if len(reason) > 160 else "")
        super().__init__(f"corrupt {what} {path} ({type(cause).__name__}{': ' + reason if reason else ''}): {hint}")
        self.what = what
        self.path = path
        self.hint = hint


def move_aside_hint(path: str, consequence: str) -> str:
    return f"move it aside (e.g. `mv {path} {path}.corrupt`) and resume the run: {consequence}"


def never_retry_corruption(task, task_run, state) -> bool:
    """A Prefect ``retry_condition_fn``: retry anything but a corrupt file."""
    return not isinstance(getattr(state, "data", None), CorruptFileError)
