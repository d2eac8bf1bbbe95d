"""The annotator and cost report (``gear labels report``, ``labels/report.md`` +
``labels/workers.csv``): a run answered by simulated workers through the local MTurk
server (two careful workers and a spammer who always answers "left"), numbers pinned."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest

from envs import make_env
from flows.cli import main as gear_main
from gear_testing.mturk_server import LocalMTurkServer, mturk_client
from gear_testing.s3_server import s3_store
from gear_testing.simulated_workers import StoreEyes, make_workforce, work_all
from infra.crowd_report import crowd_report, majority_agreement, records_requester
from infra.mturk_client import MTurkConfig, MTurkRequester
from infra.shards import RunStore

ENV = make_env("four_rooms")


def _pairs(n: int) -> pd.DataFrame:
    st = np.random.default_rng(0).uniform(-0.55, 0.55, size=(n, 3, 2))
    return pd.DataFrame({"pair_id": [f"req-0-p{k:03d}" for k in range(n)], "s_i": st[:, 0].tolist(),
                         "s_j": st[:, 1].tolist(), "goal": st[:, 2].tolist(), "request_id": "req-0"})


@pytest.fixture()
def crowd_run(s3_endpoint):
    """16 pairs in 2 HITs of 3 assignments ($0.50, no Masters: $0.60 an approved
    assignment with MTurk's 20% commission), each HIT answered by both careful workers
    and the spammer, harvested once."""
    with LocalMTurkServer() as mturk:
        store = s3_store(s3_endpoint)
        run = RunStore(store, "report-run")
        config = MTurkConfig(assignments_per_hit=3, budget_usd=20.0, use_masters=False)
        requester = MTurkRequester(mturk_client(mturk.url), ENV, config, store)
        rng = np.random.default_rng(0)
        requester.launch_batch(run, "req-0", _pairs(16), rng)
        work_all(mturk.backend, make_workforce(ENV, StoreEyes(store), {"careful": 2, "spammer_left": 1}, rng), rng)
        requester.harvest(run)
        yield store, run, requester


def test_report_per_worker_and_costs_with_a_spammer(crowd_run):
    _, run, requester = crowd_run
    report = crowd_report(run, requester, success=(0.8, 12000))
    w = report.workers.set_index("worker_id")
    careful = sorted(i for i in w.index if "CAREFUL" in i)
    (spammer,) = [i for i in w.index if "SPAMMERLEFT" in i]
    assert len(careful) == 2 and len(w) == 3
    spam = w.loc[spammer]
    # always "left": right on the 2 of 4 controls whose answer is left, in each of 2 HITs; rejected, unpaid
    assert (spam["assignments"], spam["accepted"], spam["rejected"]) == (2, 0, 2)
    assert (spam["control_correct"], spam["control_total"], spam["control_agreement"]) == (4, 8, 0.5)
    assert spam["labels"] == 0 and spam["cost_usd"] == 0 and spam["majority_compared"] == 0
    for name in careful:
        c = w.loc[name]
        assert (c["assignments"], c["accepted"], c["rejected"], c["labels"]) == (2, 2, 0, 16)
        # 2 approved assignments at $0.50 + 20% commission ($0.10) each
        assert c["reward_usd"] == pytest.approx(1.00) and c["cost_usd"] == pytest.approx(1.20)
        assert c["control_total"] == 8 and c["control_agreement"] >= 7 / 8
        assert c["majority_compared"] > 0 and c["majority_agreement"] >= 0.75
    t = report.totals
    assert (t["hits"], t["assignments"], t["accepted"], t["rejected"], t["labels"]) == (2, 6, 4, 2, 32)
    assert t["spent_usd"] == pytest.approx(2.40) == pytest.approx(w["cost_usd"].sum())
    assert t["spent_usd"] == pytest.approx(requester.costs(run)["spent_usd"])  # the requester's own reckoning
    assert t["committed_usd"] == pytest.approx(requester.costs(run)["committed_usd"]) == pytest.approx(2 * 3 * 0.60)
    assert t["usd_per_label"] == pytest.approx(2.40 / 32)
    assert t["usd_per_success_point"] == pytest.approx(2.40 / 80)  # $ per percentage point of success
    md = report.markdown()
    assert f"| {spammer} | 2 | 0 | 2 | 0 | 4/8 (50%) | n/a | 0 | $0.00 |" in md
    assert "Cost per accepted label: $0.075" in md and "0.80 at 12,000 env steps" in md
    csv = pd.read_csv(io.BytesIO(report.workers_csv()))
    assert list(csv["worker_id"]) == list(report.workers["worker_id"]) and csv["cost_usd"].sum() == pytest.approx(2.40)


def test_majority_agreement_counted_by_hand():
    labels = pd.DataFrame({
        "pair_id": ["p1", "p1", "p1", "p2", "p2", "p3", "p3"],
        "annotator": ["a", "b", "c", "a", "b", "a", "b"],
        "answer": ["i", "i", "j", "i", "j", "unknown", "j"],
    })
    got = majority_agreement(labels).set_index("annotator")
    # p1: a and b agree with the others' majority (i vs i,j -> tie for a? others of a are b:i, c:j -> tie)
    # a: p1 others (i, j) tie -> not compared; p2 others (j) -> compared, disagrees; p3 unknown -> not counted
    assert (got.loc["a", "majority_compared"], got.loc["a", "majority_agreed"]) == (1, 0)
    # b: p1 others (i, j) tie; p2 others (i) disagree; p3 no decided others
    assert (got.loc["b", "majority_compared"], got.loc["b", "majority_agreed"]) == (1, 0)
    # c: p1 others (i, i) -> majority i, c said j
    assert (got.loc["c", "majority_compared"], got.loc["c", "majority_agreed"]) == (1, 0)
    more = pd.concat([labels, pd.DataFrame({"pair_id": ["p1"], "annotator": ["d"], "answer": ["i"]})])
    got = majority_agreement(more).set_index("annotator")
    assert (got.loc["a", "majority_compared"], got.loc["a", "majority_agreed"]) == (2, 1)  # p1: others i, j, i


def test_gear_labels_report_prints_writes_and_prices_from_the_latest_evaluation(crowd_run, s3_endpoint, tmp_path,
                                                                               monkeypatch, capsys):
    store, run, _ = crowd_run
    run.write_state({"config": {}, "mlflow_run_id": "0" * 32, "tracking_uri": "sqlite:///unused.db",
                     "completed_rounds": 3})
    run.write_record("round-000002", {"step": 6000, "metrics": {"eval_success_rate": 0.5}})
    run.write_record("round-000003", {"step": 8000, "metrics": {"labels_total": 32.0}})  # not evaluated
    for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                 "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    out = tmp_path / "report"
    code = gear_main(["labels", "report", "--run-id", "report-run", "--data-dir", f"s3://{store.bucket}/gear",
                      "--s3-endpoint-url", s3_endpoint, "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "# Crowd labels of run report-run" in printed and "0.50 at 6,000 env steps" in printed
    assert "cost per success point (1 percentage point): $0.048" in printed  # $2.40 / 50 points
    assert (out / "report.md").read_text().startswith("# Crowd labels of run report-run")
    assert len(pd.read_csv(out / "workers.csv")) == 3
    assert gear_main(["labels", "report", "--run-id", "nope", "--data-dir", str(tmp_path / "empty")]) == 2
    assert "no run 'nope'" in capsys.readouterr().err


def test_records_requester_reads_and_prices_without_a_client(crowd_run):
    _, run, requester = crowd_run
    reader = records_requester(MTurkConfig())
    assert reader.costs(run) == requester.costs(run)
    with pytest.raises(RuntimeError, match="reads records only"):
        reader.image_store.presigned_url("k")
