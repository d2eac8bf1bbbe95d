"""What differs between two stored runs: the check behind the crash tests (a run killed
and resumed must equal the same run left alone).

Compared: every trajectory shard, checkpoint, comparison request and evaluation-rollout
file (bytes), the labels (every column but ``created_at``, the wall-clock time of the
answer), and the MLflow
metric histories: every key at every step exactly once, with equal values except the
wall-clock timings (``wall_seconds``, ``time_*``), whose presence is still compared.
Also: exactly one MLflow run per run id, and its status; the logged policy models and
registry versions (one per evaluated round) and the deployable-checkpoint tags.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import pandas as pd

from infra.blob_store import open_store
from infra.shards import RunStore
from infra.tracking import client_for

TIMING_KEYS = ("wall_seconds",)
TIMING_PREFIX = "time_"


def is_timing(key: str) -> bool:
    return key in TIMING_KEYS or key.startswith(TIMING_PREFIX)


@dataclass
class RunDiff:
    differences: list[str] = field(default_factory=list)
    files_compared: int = 0
    metric_points: int = 0

    @property
    def same(self) -> bool:
        return not self.differences

    def __str__(self) -> str:
        if self.same:
            return f"same ({self.files_compared} files, {self.metric_points} metric points)"
        return f"{len(self.differences)} difference(s):\n  " + "\n  ".join(self.differences[:40])


def _files(run: RunStore, folder: str) -> dict[str, bytes]:
    prefix = f"{run.base}/{folder}/"
    return {k[len(prefix):]: run.store.get_bytes(k) for k in run.store.list(prefix)}


def _labels(run: RunStore) -> pd.DataFrame:
    labels = run.read_labels().drop(columns=["created_at"])
    return labels.sort_values("label_id").reset_index(drop=True)


def mlflow_runs(tracking_uri: str, run_id: str) -> list:
    client = client_for(tracking_uri)
    experiments = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(experiments, filter_string=f"tags.`gear.run_id` = '{run_id}'", max_results=50)


def metric_histories(tracking_uri: str, mlflow_run_id: str) -> dict[str, list[tuple[int, float]]]:
    client = client_for(tracking_uri)
    keys = client.get_run(mlflow_run_id).data.metrics.keys()
    return {k: sorted((m.step, m.value) for m in client.get_metric_history(mlflow_run_id, k)) for k in keys}


def published(tracking_uri: str, mlflow_run_id: str, run_id: str) -> dict[str, list]:
    """What the run published: its logged policy models and registry versions (by the
    round they came from) and its deployable-checkpoint tags."""
    client = client_for(tracking_uri)
    run = client.get_run(mlflow_run_id)
    models = client.search_logged_models([run.info.experiment_id],
                                         filter_string=f"tags.`gear.run_id` = '{run_id}'", max_results=1000)
    versions = client.search_model_versions(f"tags.`gear.run_id` = '{run_id}'")
    return {"logged models": sorted((int(m.tags["gear.round"]), str(m.status)) for m in models),
            "model versions": sorted((v.name, int(v.tags["gear.round"])) for v in versions),
            "deployable tags": sorted((k, v) for k, v in run.data.tags.items()
                                      if k.startswith("gear.deployable_") and k != "gear.deployable_model_uri")}


def diff_runs(data_a: str, data_b: str, run_id: str, endpoint_url: str | None = None) -> RunDiff:
    """Run ``run_id`` under data dir ``data_a`` against the same run id under ``data_b``."""
    out = RunDiff()
    a, b = (RunStore(open_store(d, endpoint_url=endpoint_url), run_id) for d in (data_a, data_b))
    for folder in ("trajectories", "checkpoints", "requests", "evaluations"):
        fa, fb = _files(a, folder), _files(b, folder)
        for name in sorted(set(fa) | set(fb)):
            if name not in fa or name not in fb:
                out.differences.append(f"{folder}/{name}: only in {'the first' if name in fa else 'the second'} run")
            elif fa[name] != fb[name]:
                out.differences.append(f"{folder}/{name}: different bytes")
            out.files_compared += 1
    la, lb = _labels(a), _labels(b)
    if not la.equals(lb):
        out.differences.append(f"labels differ ({len(la)} vs {len(lb)} rows)")
    out.files_compared += len(a.label_keys())
    sa, sb = a.read_state(), b.read_state()
    histories, publications = [], []
    for state, data in ((sa, data_a), (sb, data_b)):
        runs = mlflow_runs(state["tracking_uri"], run_id)
        if len(runs) != 1:
            out.differences.append(f"{len(runs)} MLflow runs for run id {run_id!r} under {data}")
        status = client_for(state["tracking_uri"]).get_run(state["mlflow_run_id"]).info.status
        if status != "FINISHED":
            out.differences.append(f"the MLflow run under {data} is {status}, not FINISHED")
        histories.append(metric_histories(state["tracking_uri"], state["mlflow_run_id"]))
        publications.append(published(state["tracking_uri"], state["mlflow_run_id"], run_id))
    for what in publications[0]:
        if publications[0][what] != publications[1][what]:
            out.differences.append(f"{what}: {publications[0][what]} vs {publications[1][what]}")
    ha, hb = histories
    for key in sorted(set(ha) | set(hb)):
        pa, pb = ha.get(key, []), hb.get(key, [])
        for points, which in ((pa, "first"), (pb, "second")):
            repeated = [s for s, n in Counter(s for s, _ in points).items() if n > 1]
            if repeated:
                out.differences.append(f"metric {key}: step(s) {repeated} logged more than once in the {which} run")
        steps_a, steps_b = [s for s, _ in pa], [s for s, _ in pb]
        if steps_a != steps_b:
            out.differences.append(f"metric {key}: steps {steps_a} vs {steps_b}")
        elif not is_timing(key) and [v for _, v in pa] != [v for _, v in pb]:
            out.differences.append(f"metric {key}: values {[v for _, v in pa]} vs {[v for _, v in pb]}")
        out.metric_points += len(pa)
    return out
