"""MLflow tracking: one experiment per env, one run per training run.

Everything goes through ``MlflowClient`` with explicit run ids (no global active run),
so tasks can log from any thread or machine that reaches the tracking store. Metrics
are logged in batches, one call per round.
"""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3
import tempfile
import threading
import time
import uuid
from pathlib import Path
from urllib.parse import urlparse

from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from infra.crash_points import crash_point

MAX_PARAM_LEN = 6000
log = logging.getLogger(__name__)


def gear_home() -> Path:
    """Where gear keeps what belongs to no data dir: ``$GEAR_HOME``, else
    ``$XDG_DATA_HOME/gear``, else ``~/.local/share/gear``."""
    if os.environ.get("GEAR_HOME"):
        return Path(os.environ["GEAR_HOME"]).expanduser().resolve()
    return (Path(os.environ.get("XDG_DATA_HOME") or "~/.local/share").expanduser() / "gear").resolve()


def default_tracking_uri(data_dir: str) -> str:
    """A SQLite store inside the data dir; for an S3 data dir, one per bucket and prefix
    under ``gear_home()/tracking/`` (the same whatever folder gear is started from; a
    resumed run uses the store recorded in its run.json)."""
    if str(data_dir).startswith("s3://"):
        parsed = urlparse(str(data_dir))
        parts = [parsed.netloc] + [p for p in parsed.path.split("/") if p]
        return f"sqlite:///{gear_home().joinpath('tracking', *parts, 'mlflow.db')}"
    return f"sqlite:///{(Path(data_dir).expanduser().resolve() / 'mlflow.db')}"


_PREPARED: set[str] = set()
_PREPARE_LOCK = threading.Lock()


def _sqlite_path(tracking_uri: str) -> Path | None:
    return Path(tracking_uri[len("sqlite:///"):]) if tracking_uri.startswith("sqlite:///") else None


def _schema_head() -> str | None:
    try:
        from mlflow.store.db.utils import _get_latest_schema_revision

        return _get_latest_schema_revision()
    except Exception:  # a private helper: without it, a half-made store is not detected
        return None


def _is_half_made(db: Path) -> bool:
    """A SQLite MLflow store whose set-up was cut short (by an older gear killed while
    MLflow created its tables): not at the schema head, and no run in it."""
    head = _schema_head()
    if head is None:
        return False
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        version = con.execute("SELECT version_num FROM alembic_version").fetchone() if "alembic_version" in tables else None
        if version and version[0] == head:
            return False
        return "runs" not in tables or con.execute("SELECT count(*) FROM runs").fetchone()[0] == 0
    except sqlite3.DatabaseError:
        return True
    finally:
        con.close()


def prepare_tracking_store(tracking_uri: str) -> None:
    """Make a SQLite tracking store so that a kill cannot leave it half-made: MLflow
    builds its tables in a temporary file beside it, which is then linked into place
    whole. A store half-made by an older version (tables cut short, no run) is moved
    aside (``mlflow.db.half-made-<time>``) and built again. Other URIs are left to MLflow."""
    db = _sqlite_path(tracking_uri)
    if db is None or tracking_uri in _PREPARED:
        return
    with _PREPARE_LOCK:
        if tracking_uri in _PREPARED:
            return
        db.parent.mkdir(parents=True, exist_ok=True)
        for stale in db.parent.glob(f"{db.name}.building-*"):
            pid = stale.name.split("-")[1]
            if pid.isdigit() and not Path(f"/proc/{pid}").exists():
                stale.unlink(missing_ok=True)
        if db.exists() and _is_half_made(db):
            aside = db.with_name(f"{db.name}.half-made-{time.strftime('%Y%m%d-%H%M%S')}")
            db.rename(aside)
            log.warning("the MLflow store %s was half-made (its set-up was interrupted, it holds no run): "
                        "moved aside to %s and built again", db, aside.name)
        if not db.exists():
            tmp = db.with_name(f"{db.name}.building-{os.getpid()}-{uuid.uuid4().hex[:6]}")
            template = empty_store_template()
            if template is not None:  # a copy of an empty store at the schema head: no migrations to run
                shutil.copyfile(template, tmp)
                _point_default_experiment_here(tmp)
            else:
                _build_empty_store(tmp)
            crash_point("mlflow.setup")
            _link_into_place(tmp, db)
        _PREPARED.add(tracking_uri)


def _build_empty_store(path: Path) -> None:
    """An MLflow SQLite store at ``path`` with every table (MLflow's migrations: seconds)."""
    client = MlflowClient(tracking_uri=f"sqlite:///{path}")
    client.search_experiments(max_results=1)  # creates every table
    engine = getattr(getattr(client._tracking_client, "store", None), "engine", None)
    if engine is not None:
        engine.dispose()


def _link_into_place(tmp: Path, db: Path) -> None:
    try:
        os.link(tmp, db)  # atomic, and never over a store another process made meanwhile
    except FileExistsError:
        pass
    finally:
        tmp.unlink(missing_ok=True)


def _point_default_experiment_here(db: Path) -> None:
    """MLflow's "Default" experiment of a new store keeps its artifacts under
    ``./mlruns`` of the process that made the store: the same for a copied template."""
    con = sqlite3.connect(db)
    try:
        con.execute("UPDATE experiments SET artifact_location = ? WHERE experiment_id = 0",
                    (os.path.abspath(os.path.join("mlruns", "0")),))
        con.commit()
    finally:
        con.close()


def empty_store_template() -> Path | None:
    """An empty MLflow SQLite store at this MLflow's schema head, kept under
    ``gear_home()/templates/`` and built once (``make install`` builds it), so that a new
    run's store is a file copy instead of MLflow's migrations. None when the schema
    head cannot be read (then each store is built by MLflow)."""
    head = _schema_head()
    if head is None:
        return None
    import mlflow

    path = gear_home() / "templates" / f"mlflow-{mlflow.__version__}-{head}.db"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.building-{os.getpid()}-{uuid.uuid4().hex[:6]}")
        _build_empty_store(tmp)
        _link_into_place(tmp, path)
    return path


def default_artifact_root(tracking_uri: str) -> str | None:
    if tracking_uri.startswith("sqlite:///"):
        return (Path(tracking_uri[len("sqlite:///"):]).parent / "mlartifacts").as_uri()
    return None


def check_tracking_uri(tracking_uri: str | None) -> None:
    """Refuses, in one line, a tracking URI whose scheme MLflow has no store for."""
    if tracking_uri is None:
        return
    scheme = urlparse(str(tracking_uri)).scheme
    try:
        from mlflow.tracking._tracking_service.utils import _tracking_store_registry

        known = {k for k in _tracking_store_registry._registry if k}
    except Exception:  # a private registry: without it, MLflow's own error stands
        return
    if scheme and scheme not in known:
        raise ValueError(f"--tracking-uri {tracking_uri!r}: MLflow has no tracking store for {scheme}://; accepted: "
                         "sqlite:///PATH, http(s)://HOST:PORT (an MLflow server), postgresql://, mysql://, "
                         "mssql://, file:///PATH, databricks")


def client_for(tracking_uri: str) -> MlflowClient:
    prepare_tracking_store(tracking_uri)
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


def find_unstarted_run(client: MlflowClient, experiment_id: str, run_id: str) -> str | None:
    """The MLflow run tagged ``gear.run_id=run_id`` in the experiment that has no metric
    yet (made by a start killed before it wrote run.json), or None. A run with metrics
    belongs to an earlier run of that id whose data dir is gone: it is not reused."""
    runs = client.search_runs([experiment_id], filter_string=f"tags.`gear.run_id` = '{run_id}'",
                              order_by=["attributes.start_time ASC"], max_results=50)
    return next((r.info.run_id for r in runs if not r.data.metrics), None)


def start_run(client: MlflowClient, experiment_id: str, run_name: str, params: dict[str, str],
              tags: dict[str, str]) -> str:
    """The MLflow run of gear run ``tags['gear.run_id']``: found by that tag if an earlier
    start made it (and was killed before writing run.json), else created; its params
    are logged either way (logging a param again with the same value is a no-op)."""
    found = find_unstarted_run(client, experiment_id, tags["gear.run_id"])
    mlflow_run_id = found or client.create_run(experiment_id, run_name=run_name, tags=tags).info.run_id
    items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in sorted(params.items())]
    for i in range(0, len(items), 100):
        client.log_batch(mlflow_run_id, params=items[i : i + 100])
    return mlflow_run_id


def log_metrics(client: MlflowClient, run_id: str, metrics: dict[str, float], step: int,
                timestamp_ms: int | None = None) -> None:
    now = int(time.time() * 1000) if timestamp_ms is None else int(timestamp_ms)
    items = [Metric(k, float(v), now, int(step)) for k, v in sorted(metrics.items())
             if v is not None and v == v]  # NaN means "not measured this round"
    if items:
        client.log_batch(run_id, metrics=items)


def logged_at_step(client: MlflowClient, run_id: str, key: str, step: int) -> bool:
    """Whether metric ``key`` has a value at ``step`` (a batch is logged whole, so one
    key tells whether a round's batch reached the store)."""
    return any(m.step == int(step) for m in client.get_metric_history(run_id, key))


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


SUCCESS_CURVE_ARTIFACT = ("figures", "success_curve.png")


def log_success_curve(client: MlflowClient, run_id: str, title: str, episodes: int | None = None) -> None:
    """(Re)draws the run's success curve from its logged evaluations and logs it as
    ``figures/success_curve.png`` (one file, replaced at each evaluation)."""
    from infra.run_figures import success_curve_png

    def history(key: str) -> list[tuple[int, float]]:
        return [(m.step, m.value) for m in client.get_metric_history(run_id, key)]

    sampled = history("eval_success_rate")
    if not sampled:
        return
    deployable = client.get_run(run_id).data.tags.get("gear.deployable_env_steps")
    png = success_curve_png(title, sampled, history("eval_success_low"), history("eval_success_high"),
                            history("eval_greedy_success_rate"),
                            deployable_step=int(deployable) if deployable else None, episodes=episodes,
                            memory=history("eval_memory_success_rate"))
    log_bytes(client, run_id, png, *SUCCESS_CURVE_ARTIFACT)
