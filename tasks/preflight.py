"""Before a run is resumed: every stored file the next rounds will read is read once,
so a corrupt one stops the resume before anything is changed (MLflow status, run.json,
stored files), with one line naming it (``infra.corruption.CorruptFileError``).

The shards and labels read here stay in the process's shard cache, where the first
round's tasks find them, so on the default task runner the check costs only the
checkpoint decoding."""

from __future__ import annotations

import re

from tasks.context import RunContext
from tasks.models import load_latest_classifier, load_latest_density, load_latest_policy, load_latest_proximity

_RECORD_ROUND_RE = re.compile(r"-(\d{6})(?:-c\d+)?\.json$")


def check_run_files(ctx: RunContext, completed_rounds: int) -> None:
    """Reads the run's trajectory shards, labels, comparison requests, the records of
    the rounds not completed, and its newest checkpoint of each kind."""
    store, c = ctx.store, ctx.config
    for key in store.shards():
        store.read_shard(key)
    store.read_labels()
    for request_id in store.request_ids():
        store.read_request(request_id)
    for key in store.store.list(f"{store.base}/records/"):
        m = _RECORD_ROUND_RE.search(key)
        if m and int(m.group(1)) >= completed_rounds:  # what the resumed rounds will read
            store.read_record(key.rsplit("/", 1)[1][: -len(".json")])
    load_latest_policy(ctx)
    if c.uses_labels:
        load_latest_proximity(ctx)
    if c.uses_density:
        load_latest_density(ctx)
    if c.reward == "classifier":
        load_latest_classifier(ctx)
