"""MLflow tracking: one experiment per env, one run per training run.

Everything goes through ``MlflowClient`` with explicit run ids (no global active run),
so tasks can log from any thread or machine that reaches the tracking store. Metrics
are logged in batches, one call per round.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

MAX_PARAM_LEN = 6000


def default_tracking_uri(data_dir: str) -> str:
    """A SQLite store inside the data dir (or ./mlflow.db beside an S3 data dir)."""
    if str(data_dir).startswith("s3://"):
        return f"sqlite:///{Path('mlflow.db').resolve()}"
    return f"sqlite:///{(Path(data_dir).expanduser().resolve() / 'mlflow.db')}"


def default_artifact_root(tracking_uri: str) -> str | None:
    if tracking_uri.startswith("sqlite:///"):
        return (Path(tracking_uri[len("sqlite:///"):]).parent / "mlartifacts").as_uri()
    return None


def client_for(tracking_uri: str) -> MlflowClient:
    return MlflowClient(tracking_uri=tracking_uri)


def ensure_experiment(client: MlflowClient, name: str, artifact_root: str | None) -> str:
    """The experiment called ``name``, created if missing (when two processes create it
    at once, the one that loses reads the other's)."""
    from mlflow.exceptions import MlflowException

    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = f"{artifact_root}/{name}" if artifact_root else None
    try:
        return client.create_experiment(name, artifact_location=location)
    except MlflowException as exc:
        if exc.error_code != "RESOURCE_ALREADY_EXISTS" or client.get_experiment_by_name(name) is None:
            raise
        return client.get_experiment_by_name(name).experiment_id


def start_run(client: MlflowClient, experiment_id: str, run_name: str, params: dict[str, str],
              tags: dict[str, str]) -> str:
    run = client.create_run(experiment_id, run_name=run_name, tags=tags)
    items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in sorted(params.items())]
    for i in range(0, len(items), 100):
        client.log_batch(run.info.run_id, params=items[i : i + 100])
    return run.info.run_id


def log_metrics(client: MlflowClient, run_id: str, metrics: dict[str, float], step: int) -> None:
    now = int(time.time() * 1000)
    items = [Metric(k, float(v), now, int(step)) for k, v in sorted(metrics.items())
             if v is not None and v == v]  # NaN means "not measured this round"
    if items:
        client.log_batch(run_id, metrics=items)


def log_bytes(client: MlflowClient, run_id: str, data: bytes, artifact_path: str, filename: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, filename)
        with open(path, "wb") as fh:
            fh.write(data)
        client.log_artifact(run_id, path, artifact_path=artifact_path)


def download_bytes(tracking_uri: str, run_id: str, artifact: str) -> bytes:
    """The bytes of one artifact of a run (e.g. ``checkpoints/policy-000010.pt``)."""
    client = client_for(tracking_uri)
    with tempfile.TemporaryDirectory() as tmp:
        local = client.download_artifacts(run_id, artifact, tmp)
        return Path(local).read_bytes()


def ui_command(tracking_uri: str) -> str:
    return f"mlflow ui --backend-store-uri {tracking_uri}"
