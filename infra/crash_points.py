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

# Every point, in the order a run first reaches them (the round's training tasks run
# side by side, so their order among themselves varies). The crash-point test kills a
# run at each of them in turn.
CRASH_POINTS = (
    "store.before_rename",               # a stored file written to its temporary name, not renamed
    "mlflow.setup",                      # MLflow's tables built in a temporary file, not linked into place
    "run.after_create",                  # the MLflow run exists, run.json does not
    "run.after_state",                   # run.json written, no round started
    "collect.start",                     # a collect task started
    "collect.before_shard",              # its record written, its shard not
    "collect.after_shard",               # the shard renamed into place, the task not returned
    "label_request.before_record",       # the answers stored (oracle), the request not recorded
    "harvest_labels.before_record",      # the harvest done, its record not written
    "train_density.after_checkpoint",    # each training task: checkpoint written, task not returned
    "train_proximity.after_checkpoint",
    "train_policy.after_checkpoint",
    "evaluate.before_record",            # evaluated and artifacts logged, the record not written
    "publish.after_model",               # the policy logged as an MLflow Model, not registered
    "publish.before_record",             # registered and tagged, the choice not recorded
    "round.after_record",                # the round's metrics recorded, not logged
    "round.after_metrics",               # logged to MLflow, run.json not advanced
    "round.after_state",                 # run.json advanced
    "run.before_finish",                 # every round done, the MLflow run not marked FINISHED
)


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
