"""A resume that cannot go on changes nothing and says why in one line; an S3 run is
self-contained; an MLflow store half-made by a kill is repaired.

One tiny finished run is copied for each corruption (the copies share the run's MLflow
store, which run.json names, so "the MLflow run stays FINISHED" is checked on the real
one)."""

import hashlib
import os
import shutil
import sqlite3
from pathlib import Path

import pytest

from flows.cli import main as cli_main
from flows.gear_flow import gear_run_flow
from infra.blob_store import open_store
from infra.shards import RunStore
from infra.tracking import client_for, default_tracking_uri, prepare_tracking_store
from tests.test_flow import _overrides

RUN_ID = "fragile"
TINY_ARGS = ["--set", "round_steps=400", "--set", "warmup_steps=400", "--set", "labels_per_round=20",
             "--set", "eval_every_rounds=2", "--set", "eval_episodes=2", "--set", "policy.updates_per_round=20",
             "--set", "proximity.steps=20", "--set", "exploration.n_candidates=100", "--set", "eval_video_frames=4"]


@pytest.fixture(scope="module")
def finished(prefect_harness, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("fragile")
    summary = gear_run_flow(steps=800, seed=2, data_dir=str(data_dir), run_id=RUN_ID, overrides=_overrides())
    return data_dir, summary


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and "mlflow.db" not in p.name and "mlartifacts" not in str(p)}


def _resume(data_dir: Path, capsys, steps: int = 1200) -> tuple[int, str]:
    code = cli_main(["run", "--run-id", RUN_ID, "--data-dir", str(data_dir), "--steps", str(steps), "--seed", "2"])
    return code, capsys.readouterr().err


def _garble(path: Path, how: str) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncate" else os.urandom(len(data)))


@pytest.mark.parametrize("victim, how, named", [
    ("checkpoints/policy-000001.pt", "garbage", "corrupt checkpoint"),
    ("trajectories/shard-000000-c000.parquet", "truncate", "corrupt trajectory shard"),
    ("run.json", "truncate", "corrupt run state"),
    ("labels/oracle-round-000001.parquet", "garbage", "corrupt label shard"),
])
def test_a_corrupt_file_stops_the_resume_in_one_line_and_changes_nothing(finished, tmp_path, capsys, victim, how, named):
    data_dir, summary = finished
    copy = tmp_path / "copy"
    shutil.copytree(data_dir, copy)
    target = copy / "runs" / RUN_ID / victim
    _garble(target, how)
    before = _snapshot(copy)
    client = client_for(summary["tracking_uri"])
    status_before = client.get_run(summary["mlflow_run_id"]).info.status

    code, err = _resume(copy, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert named in lines[0] and str(target) in lines[0], lines[0]
    assert ("move it aside" in lines[0]) or ("restore it" in lines[0])
    assert _snapshot(copy) == before  # run.json, shards, checkpoints, labels: untouched
    assert client.get_run(summary["mlflow_run_id"]).info.status == status_before == "FINISHED"


def test_moving_the_corrupt_checkpoint_aside_lets_the_run_go_on(finished, tmp_path, capsys):
    data_dir, summary = finished
    copy = tmp_path / "copy"
    shutil.copytree(data_dir, copy)
    ck = copy / "runs" / RUN_ID / "checkpoints" / "policy-000001.pt"
    _garble(ck, "garbage")
    assert _resume(copy, capsys)[0] == 2
    ck.rename(ck.with_name(ck.name + ".corrupt"))
    code, err = _resume(copy, capsys)
    assert code == 0, err
    state = RunStore(open_store(str(copy)), RUN_ID).read_state()
    assert state["completed_rounds"] == 2 and state["config"]["steps"] == 1200
    assert (copy / "runs" / RUN_ID / "checkpoints" / "policy-000002.pt").exists()


def test_an_s3_run_resumes_from_any_folder_with_its_tracking_store_in_gear_home(prefect_harness, s3_endpoint, tmp_path,
                                                                                monkeypatch, capsys):
    import boto3

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setenv("GEAR_HOME", str(tmp_path / "gear-home"))
    boto3.client("s3", endpoint_url=s3_endpoint).create_bucket(Bucket="selfcontained")
    data_dir = "s3://selfcontained/lab/runs"
    args = ["run", "--data-dir", data_dir, "--s3-endpoint-url", s3_endpoint, "--run-id", "on-s3", "--seed", "4",
            "--method", "gcsl", *TINY_ARGS]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    assert cli_main(args + ["--steps", "800"]) == 0
    expected = tmp_path / "gear-home" / "tracking" / "selfcontained" / "lab" / "runs" / "mlflow.db"
    assert default_tracking_uri(data_dir) == f"sqlite:///{expected}" and expected.exists()
    assert list((tmp_path / "a").iterdir()) == []  # nothing in the folder gear was started from
    monkeypatch.chdir(tmp_path / "b")
    assert cli_main(args + ["--steps", "1200"]) == 0
    out = capsys.readouterr().out
    assert "at 1200 env steps" in out
    client = client_for(f"sqlite:///{expected}")
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()],
                              filter_string="tags.`gear.run_id` = 'on-s3'")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert [m.step for m in client.get_metric_history(runs[0].info.run_id, "env_steps")] == [400, 800, 1200]


def test_gear_run_help_names_the_s3_endpoint_option(capsys):
    with pytest.raises(SystemExit):
        cli_main(["run", "--help"])
    out = capsys.readouterr().out
    assert "--s3-endpoint-url" in out and "AWS_ENDPOINT_URL_S3" in out and "GEAR_HOME" in out


def test_a_half_made_mlflow_store_is_moved_aside_and_built_again(tmp_path):
    """An older gear killed while MLflow created its tables left the initial tables
    without the migrations: MLflow then fails on every open ('table ... already
    exists'). Such a store (no run in it) is moved aside and built anew."""
    from mlflow.store.db.base_sql_model import Base  # noqa: F401  (the models register their tables)
    from mlflow.store.db.utils import InitialBase, create_sqlalchemy_engine_with_retry

    db = tmp_path / "mlflow.db"
    engine = create_sqlalchemy_engine_with_retry(f"sqlite:///{db}")
    InitialBase.metadata.create_all(engine)  # what a kill right after "Creating initial MLflow database tables" leaves
    engine.dispose()
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT count(*) FROM runs").fetchone()[0] == 0
    uri = f"sqlite:///{db}"
    prepare_tracking_store(uri)
    aside = [p.name for p in tmp_path.iterdir() if ".half-made-" in p.name]
    assert len(aside) == 1
    client = client_for(uri)
    exp = client.create_experiment("works")
    assert client.create_run(exp).info.status == "RUNNING"


def test_a_store_in_use_is_never_moved_aside(finished):
    _, summary = finished
    db = Path(summary["tracking_uri"][len("sqlite:///"):])
    from infra.tracking import _is_half_made

    assert not _is_half_made(db)
