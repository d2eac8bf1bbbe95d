"""Crowd trouble never stops the robot: a label request that raises (MTurk throttling
CreateHIT) is logged with its reason, counted in MLflow (``label_errors``) and asked
again with backoff (rounds r+1, r+3, ...), while every round still collects and trains;
a batch refused for the budget is recorded as refused, never as requested; a harvest
that raises is counted and tried again 1, 2, 4 ... rounds later."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from envs import make_env
from flows.gear_flow import gear_run_flow
from gear_core.config import RunConfig
from gear_testing.mturk_server import LocalMTurkServer, MTurkError
from gear_testing.s3_server import s3_store
from gear_testing.simulated_workers import StoreEyes, answering, make_workforce
from infra.blob_store import open_store
from infra.label_sources import HarvestReport
from infra.mturk_client import MTurkRequester
from infra.shards import RunStore
from infra.tracking import client_for
from tasks import labels as label_tasks
from tasks.context import RunContext
from tasks.labels import harvest_labels, retry_round
from tests.test_flow import _overrides

OUTAGE_ROUNDS = (1, 2, 3)  # CreateHIT is throttled while the robot collects these rounds


def test_retry_rounds_back_off():
    assert [retry_round(1, 1), retry_round(2, 2), retry_round(4, 3), retry_round(8, 4)] == [2, 4, 8, 16]
    first = 3  # a request of round 3 failing every time is tried at 3, 4, 6, 10, 18
    tries = [first]
    for k in range(1, 5):
        tries.append(retry_round(tries[-1], k))
    assert tries == [3, 4, 6, 10, 18]


@pytest.fixture()
def throttled_crowd(monkeypatch, s3_endpoint, tmp_path):
    """The local MTurk server, whose CreateHIT refuses every call (a RequestError, as
    MTurk's rate limit answers) while the run's newest trajectory shard is of an outage
    round; simulated workers answering in the background."""
    with LocalMTurkServer() as mturk:
        images = s3_store(s3_endpoint, bucket="gear-trouble-images")
        for k, v in {"AWS_ACCESS_KEY_ID": "AKIATROUBLETEST00001", "AWS_SECRET_ACCESS_KEY": "trouble",
                     "AWS_DEFAULT_REGION": "us-east-1", "GEAR_MTURK_ENDPOINT": mturk.url,
                     "GEAR_MTURK_IMAGE_STORE": f"s3://{images.bucket}/gear", "GEAR_MTURK_S3_ENDPOINT": s3_endpoint,
                     "GEAR_MTURK_BUDGET_USD": "7.00", "GEAR_MTURK_ASSIGNMENTS": "1"}.items():
            monkeypatch.setenv(k, v)
        shards = tmp_path / "runs" / "trouble" / "trajectories"
        create = mturk.backend.op_CreateHIT

        def throttled(req):
            newest = max((int(p.name.split("-")[1]) for p in shards.glob("shard-*.parquet")), default=-1)
            if newest in OUTAGE_ROUNDS:
                raise MTurkError("Rate exceeded: this requester sent too many CreateHIT requests",
                                 turk_code="AWS.MechanicalTurk.ThrottlingException")
            return create(req)

        mturk.backend.op_CreateHIT = throttled
        rng = np.random.default_rng(0)
        workers = make_workforce(make_env("four_rooms"), StoreEyes(images), {"careful": 4}, rng)
        with answering(mturk.backend, workers, rng):
            yield mturk


def test_a_throttled_request_never_stops_the_round_and_is_asked_again(prefect_harness, throttled_crowd, tmp_path,
                                                                      caplog):
    caplog.set_level(logging.WARNING)
    over = _overrides() | {"warmup_steps": 200, "round_steps": 200, "labels_per_round": 16, "eval_every_rounds": 5}
    summary = gear_run_flow(steps=1200, seed=0, labeler="mturk", data_dir=str(tmp_path), run_id="trouble",
                            overrides=over)  # rounds 0..5; raises nothing
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    store = RunStore(open_store(str(tmp_path)), "trouble")
    # every round collected and trained, outage or not
    assert [k.round for k in store.shards()] == [0, 1, 2, 3, 4, 5]
    for kind in ("policy", "density"):
        for r in range(6):
            assert store.store.exists(store.checkpoint_key(kind, r)), (kind, r)
    # the proximity model trains in every round from the first whose harvest held labels (the
    # crowd answers when it answers: round 0's HIT may still be open at round 0's harvest)
    held = [store.read_record(f"harvest_labels-{r:06d}")["labels_held"] for r in range(6)]
    first = next(r for r in range(6) if held[r] > 0)
    assert first <= 1 and held[-1] > 0
    assert all(store.store.exists(store.checkpoint_key("proximity", r)) == (r >= first) for r in range(6))

    def history(key):
        return [m.value for m in sorted(client.get_metric_history(run.info.run_id, key), key=lambda m: m.step)]

    # round 1 fails (1); round 2: round 1's retry and its own (3); round 3: round 2's retry and its own (5);
    # round 4 takes rounds 1 and 3 again and its own; round 5 round 2's retry, and its own is over the budget
    assert history("label_errors") == [0, 1, 3, 5, 5, 5]
    assert history("label_requests_refused") == [0, 0, 0, 0, 0, 1]
    assert len(history("env_steps")) == 6

    def record(r):
        return store.read_record(f"label_request-{r:06d}")

    assert record(1)["outcomes"]["round-000001"]["status"] == "failed"
    assert record(2)["pending"]["round-000001"] == {
        "round": 1, "attempts": 2, "next_round": 4, "pairs": 16,
        "reason": record(2)["outcomes"]["round-000001"]["reason"]}
    assert record(3)["pending"]["round-000002"]["next_round"] == 5
    assert "Rate exceeded" in record(1)["outcomes"]["round-000001"]["reason"]
    assert {rid: o["status"] for rid, o in record(4)["outcomes"].items()} == {
        "round-000001": "requested", "round-000003": "requested", "round-000004": "requested"}
    assert record(4)["outcomes"]["round-000001"]["attempt"] == 3 and record(4)["pending"] == {"round-000002": {
        "round": 2, "attempts": 2, "next_round": 5, "pairs": 16,
        "reason": record(3)["pending"]["round-000002"]["reason"]}}
    assert record(5)["outcomes"]["round-000002"]["status"] == "requested" and record(5)["pending"] == {}

    # the refused batch: recorded as refused, its pairs kept, not listed as asked
    refusal = record(5)["outcomes"]["round-000005"]
    assert refusal["status"] == "refused" and refusal["pairs"] == 16
    assert "passes the budget cap of $7.00" in refusal["reason"]
    assert sorted(store.request_ids()) == [f"round-{r:06d}" for r in range(5)]
    assert store.has_unasked("round-000005") and len(store.read_unasked("round-000005")) == 16

    # every request asked once on MTurk: 5 requests x 2 HITs, $0.63 each, $6.30 committed
    hits = MTurkRequester.created_hits(store)
    assert sorted(h["request_id"] for h in hits) == sorted(f"round-{r:06d}" for r in range(5) for _ in range(2))
    assert len(throttled_crowd.backend.hits) == 10
    assert sum(float(h["cost_usd"]) for h in hits) == pytest.approx(6.30)
    assert run.data.metrics["labels_mturk"] > 0
    assert ("label request round-000001 failed (try 1 of 5), tried again at round 2: RequestError: An error occurred "
            "(RequestError) when calling the CreateHIT operation: Rate exceeded") in caplog.text
    assert "label request round-000005 (16 pairs) refused, not asked" in caplog.text


class FlakySource:
    """A LabelSource (the seam every labeller sits behind) whose harvest raises in some rounds."""

    name = "flaky"

    def __init__(self, calls: list, round_index: int) -> None:
        self.calls, self.round_index = calls, round_index

    def request(self, run, request_id, pairs) -> None:
        raise AssertionError("not asked in this test")

    def harvest(self, run) -> HarvestReport:
        self.calls.append(self.round_index)
        if self.round_index in (1, 2, 3, 6):
            raise ConnectionError(f"endpoint unreachable in round {self.round_index}")
        return HarvestReport(source="flaky", accepted_assignments=2, spent_usd=1.26)


def test_a_failing_harvest_is_counted_and_tried_again_with_backoff(tmp_path, monkeypatch):
    calls: list[int] = []
    monkeypatch.setattr(label_tasks, "make_label_source",
                        lambda ctx, round_index, for_request=True: FlakySource(calls, round_index))
    ctx = RunContext(config=RunConfig(labeler="web"), data_dir=str(tmp_path), run_id="flaky",
                     tracking_uri="unused", mlflow_run_id="unused")
    outs = [harvest_labels.fn(ctx, r) for r in range(9)]
    # fails at 1 (next 2), at 2 (next 4), deferred at 3, works at 4 and 5, fails at 6 (next 7), works at 7
    assert calls == [0, 1, 2, 4, 5, 6, 7, 8]
    assert [o["errors_total"] for o in outs] == [0, 1, 2, 2, 2, 2, 3, 3, 3]
    assert [o["deferred"] for o in outs] == [False, False, False, True, False, False, False, False, False]
    assert [o["next_round"] for o in outs[:4]] == [0, 2, 4, 4]
    assert outs[2]["error"] == "ConnectionError: endpoint unreachable in round 2" and outs[2]["failures"] == 2
    assert [o["spent_usd"] for o in outs] == [1.26, 1.26, 1.26, 1.26, 1.26, 1.26, 1.26, 1.26, 1.26]
    assert [o["accepted_assignments"] for o in outs] == [2, 0, 0, 0, 2, 2, 0, 2, 2]
    # recorded: run again (a resume) the rounds return what they recorded, nothing harvested twice
    assert [harvest_labels.fn(ctx, r) for r in range(9)] == outs and len(calls) == 8
    assert label_tasks.label_trouble_metrics({"errors_total": 2, "refused_total": 1}, outs[-1]) == {
        "label_errors": 5.0, "label_requests_refused": 1.0}


@pytest.mark.parametrize("pool_rounds", [5, 0])
def test_comparisons_are_drawn_from_the_last_label_pool_rounds_rounds_or_all(tmp_path, pool_rounds):
    """Round r's comparisons come from the shards of the last ``label_pool_rounds`` rounds
    (5, the default), or from every round so far (0): a state only round 0 visited is asked
    about with 0 and never with 5 at round 9; ``label_pool_rounds`` below 0 is refused."""
    import pandas as pd

    from infra.shards import TRAJECTORY_COLUMNS, ShardKey

    ctx = RunContext(config=RunConfig(label_pool_rounds=pool_rounds), data_dir=str(tmp_path), run_id="pool",
                     tracking_uri="unused", mlflow_run_id="unused")
    n = 200
    for r in range(10):
        x = np.full(n, -0.5 if r == 0 else 0.4)  # round 0 in the left rooms, the rest at the start
        df = pd.DataFrame({c: np.zeros(n, dtype=np.int64) for c in TRAJECTORY_COLUMNS})
        df = df.assign(run_id="pool", shard_id=r, row=np.arange(n), obs_0=x, obs_1=-0.4, next_obs_0=x,
                       next_obs_1=np.linspace(-0.45, -0.35, n))
        ctx.store.write_shard(ShardKey(r), df)
    asked = label_tasks.comparison_pairs(ctx, 9, 400)
    xs = np.concatenate([np.stack(asked[c].to_numpy())[:, 0] for c in ("s_i", "s_j")])
    share_left = float(np.mean(xs < 0))
    if pool_rounds == 5:
        assert share_left == 0.0
    else:  # one round in ten
        assert 0.05 < share_left < 0.15
    with pytest.raises(ValueError, match=r"label_pool_rounds must be an integer >= 0 \(0: every round so far\), got -1"):
        RunConfig(label_pool_rounds=-1)
