"""Named crash points: where a test makes the process die as a power cut would.

``crash_point("collect.after_shard")`` does nothing unless the environment variable
``GEAR_CRASH_AT`` names that point (a comma-separated list may name several); then the
process sends itself SIGKILL there: no ``finally``, no ``atexit``, no flush. With
``GEAR_CRASH_ONCE_DIR`` set, each point kills only once (a marker file in that folder
records it), so the retry or the resumed run goes past it. Used by the crash tests
(a Dask worker killed in the middle of a ``collect`` task, a run killed between two
writes); in normal runs the variable is unset and a point costs one dict lookup.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

CRASH_AT = "GEAR_CRASH_AT"
CRASH_ONCE_DIR = "GEAR_CRASH_ONCE_DIR"


def crash_point(name: str) -> None:
    wanted = os.environ.get(CRASH_AT)
    if not wanted or name not in wanted.split(","):
        return
    once_dir = os.environ.get(CRASH_ONCE_DIR)
    if once_dir:
        marker = Path(once_dir) / f"{name}.crashed"
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
    os.kill(os.getpid(), signal.SIGKILL)
