"""`gear run --labeler mturk` through the flow: the unchanged boto3 client against the
local MTurk server, HIT images on moto's S3 server, simulated workers answering in the
background. The run never waits for them; what they answer is trained on; MLflow gets
label, acceptance and cost metrics and the HIT ids, and never a credential."""

import json
import logging

import numpy as np
import pytest

from envs import make_env
from flows.gear_flow import gear_run_flow
from gear_testing.mturk_server import LocalMTurkServer
from gear_testing.s3_server import s3_store
from gear_testing.simulated_workers import StoreEyes, answering, make_workforce
from infra.tracking import client_for, download_bytes
from tests.test_flow import _overrides

SECRET = "SECRETpipeline/key+4242ZZ"


@pytest.fixture()
def crowd(monkeypatch, s3_endpoint):
    s3_url = s3_endpoint
    with LocalMTurkServer() as mturk:
        images = s3_store(s3_url, bucket="gear-pipeline-images")
        for k, v in {"AWS_ACCESS_KEY_ID": "AKIAPIPELINETEST0001", "AWS_SECRET_ACCESS_KEY": SECRET,
                     "AWS_DEFAULT_REGION": "us-east-1", "GEAR_MTURK_ENDPOINT": mturk.url,
                     "GEAR_MTURK_IMAGE_STORE": f"s3://{images.bucket}/gear", "GEAR_MTURK_S3_ENDPOINT": s3_url,
                     "GEAR_MTURK_BUDGET_USD": "40", "GEAR_MTURK_ASSIGNMENTS": "1"}.items():
            monkeypatch.setenv(k, v)
        rng = np.random.default_rng(0)
        workers = make_workforce(make_env("four_rooms"), StoreEyes(images), {"careful": 4, "spammer_left": 1}, rng)
        with answering(mturk.backend, workers, rng):
            yield mturk


def test_mturk_labels_flow_into_training_and_no_secret_reaches_mlflow(prefect_harness, crowd, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    over = _overrides() | {"labels_per_round": 16, "eval_every_rounds": 2}
    summary = gear_run_flow(steps=1200, seed=0, labeler="mturk", data_dir=str(tmp_path), run_id="crowd",
                            overrides=over)
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    assert len(crowd.backend.hits) >= 4  # a batch of 2 HITs (8 targets each) a round
    assert summary["labels_used"] > 0
    assert run.data.metrics["labels_mturk"] == summary["labels_used"]
    assert run.data.metrics["mturk_spent_usd"] > 0
    assert 0 < run.data.metrics["harvest_acceptance_rate"] <= 1
    assert client.get_metric_history(run.info.run_id, "proximity_labels")
    hit_ids = json.loads(download_bytes(summary["tracking_uri"], run.info.run_id, "mturk/hit_ids.json"))
    assert set(hit_ids) == set(crowd.backend.hits)
    report = download_bytes(summary["tracking_uri"], run.info.run_id, "labels/report.md").decode()
    assert report.startswith("# Crowd labels of run crowd") and "CAREFUL" in report  # a row a worker
    workers = download_bytes(summary["tracking_uri"], run.info.run_id, "labels/workers.csv").decode()
    assert workers.startswith("worker_id,assignments,accepted,rejected")
    # no credential in params, tags, metrics' names, artifacts or logs
    assert SECRET not in json.dumps(run.data.params) + json.dumps(run.data.tags)
    for art in (client.list_artifacts(run.info.run_id, "mturk") + client.list_artifacts(run.info.run_id, "checkpoints")
                + client.list_artifacts(run.info.run_id, "labels")):
        assert SECRET.encode() not in download_bytes(summary["tracking_uri"], run.info.run_id, art.path)
    assert SECRET not in caplog.text
