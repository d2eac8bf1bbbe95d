"""MTurk round trips: the unchanged boto3 mturk client against the local MTurk server,
images on moto's S3 server, simulated workers (careful ones, spammers, quitters)."""

from __future__ import annotations

import logging
from decimal import Decimal

import botocore.exceptions
import numpy as np
import pandas as pd
import pytest

from envs import make_env
from gear_testing.mturk_server import LocalMTurkServer, MTurkBackend, mturk_client
from gear_testing.s3_server import s3_store
from gear_testing.simulated_workers import StoreEyes, make_workforce, work_all
from infra.mturk_client import (MASTERS_QUALIFICATION, SANDBOX_ENDPOINT, BudgetExceeded, MTurkConfig,
                                MTurkLabelSource, MTurkRequester, make_mturk_source)
from infra.label_sources import RequestRefused
from infra.mturk_protocol import QUESTION_XML_LIMIT, parse_question_html, wrap_html_question
from infra.shards import RunStore, labels_to_arrays, parquet_bytes_to_df

logging.getLogger("werkzeug").setLevel(logging.ERROR)
ENV = make_env("four_rooms")


@pytest.fixture()
def mturk():
    with LocalMTurkServer() as server:
        yield server


def make_pairs(n: int, seed: int = 0, request_id: str = "req-0") -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    st = rng.uniform(-0.55, 0.55, size=(n, 3, 2))
    return pd.DataFrame({"pair_id": [f"{request_id}-p{k:03d}" for k in range(n)], "s_i": st[:, 0].tolist(),
                         "s_j": st[:, 1].tolist(), "goal": st[:, 2].tolist(), "request_id": request_id})


def setup(s3_endpoint, mturk, config: MTurkConfig | None = None, client=None):
    store = s3_store(s3_endpoint)
    run = RunStore(store, "mturk-run")
    config = config or MTurkConfig(assignments_per_hit=3, budget_usd=50.0)
    requester = MTurkRequester(client or mturk_client(mturk.url), ENV, config, store)
    return store, run, requester


MIX = {"careful": 6, "spammer_left": 1, "spammer_random": 1, "quitter": 1}


def launch_and_work(run, requester, store, mturk, n_pairs=24, mix=MIX, seed=0):
    rng = np.random.default_rng(seed)
    hit_ids = requester.launch_batch(run, "req-0", make_pairs(n_pairs, seed), rng)
    workers = make_workforce(ENV, StoreEyes(store), mix, rng)
    work_all(mturk.backend, workers, rng)
    return hit_ids


# ---- config ----------------------------------------------------------------------------
def test_config_defaults_and_validation():
    cfg = MTurkConfig()
    assert cfg.endpoint == SANDBOX_ENDPOINT and cfg.region == "us-east-1" and not cfg.production
    assert (cfg.questions_per_hit, cfg.controls_per_hit, cfg.targets_per_hit, cfg.reward) == (12, 4, 8, "0.50")
    # MTurk's price list: $0.50 + 20% commission ($0.10) + 5% Masters ($0.025, rounded half up to $0.03)
    assert cfg.cost_per_hit == Decimal("0.63") and cfg.fee_per_assignment == Decimal("0.13")
    assert cfg.qualifications() == [{"QualificationTypeId": MASTERS_QUALIFICATION["sandbox"], "Comparator": "Exists",
                                     "ActionsGuarded": "Accept"}]
    prod = MTurkConfig(production=True, budget_usd=10)
    assert prod.endpoint == "https://mturk-requester.us-east-1.amazonaws.com"
    assert prod.qualifications()[0]["QualificationTypeId"] == "2F1QJWKUDD8XADTFD2Q0G6UTO95ALH"
    with pytest.raises(ValueError, match="production=True needs a positive budget_usd"):
        MTurkConfig(production=True)
    with pytest.raises(ValueError, match=r"reward '0\.5x'"):
        MTurkConfig(reward="0.5x")
    with pytest.raises(ValueError, match=r"reward '0\.505'.*whole cents"):
        MTurkConfig(reward="0.505")
    assert MTurkConfig(reward="0.5").reward == "0.50"  # normalised to what MTurk's Reward takes
    with pytest.raises(ValueError, match="on_unreadable 'ignore' is not accepted; accepted: 'approve', 'reject'"):
        MTurkConfig(on_unreadable="ignore")
    assert MTurkConfig().on_unreadable == "approve"
    with pytest.raises(ValueError, match="lifetime_s must be between 30 and 31536000 seconds, got 29"):
        MTurkConfig(lifetime_s=29)
    with pytest.raises(ValueError, match="assignment_duration_s .* got 31536001"):
        MTurkConfig(assignment_duration_s=31536001)
    with pytest.raises(ValueError, match="url_expiry_s 3600 .* at least lifetime_s"):
        MTurkConfig(url_expiry_s=3600)
    with pytest.raises(ValueError, match="on_fail 'ignore'"):
        MTurkConfig(on_fail="ignore")
    with pytest.raises(ValueError, match="controls_per_hit"):
        MTurkConfig(controls_per_hit=12)
    custom = MTurkConfig(use_masters=False, qualification_requirements=(
        {"QualificationTypeId": "000000000000000000L0", "Comparator": "GreaterThanOrEqualTo", "IntegerValues": [95]},))
    assert custom.qualifications()[0]["IntegerValues"] == [95]


# ---- the HIT ---------------------------------------------------------------------------
def test_hit_question_is_a_small_html_document_with_presigned_images(s3_endpoint, mturk):
    store, run, requester = setup(s3_endpoint, mturk)
    hit_ids = requester.launch_batch(run, "req-0", make_pairs(20), np.random.default_rng(0))
    assert len(hit_ids) == 3  # 8 + 8 + 4 targets
    client = mturk_client(mturk.url)
    for hit_id in hit_ids:
        hit = client.get_hit(HITId=hit_id)["HIT"]
        q = hit["Question"]
        assert len(q.encode()) < QUESTION_XML_LIMIT and "data:image" not in q and "base64" not in q
        assert "<!DOCTYPE html>" in q and "<head>" in q and "<body>" in q
        assert 'action="https://workersandbox.mturk.com/mturk/externalSubmit"' in q and 'name="assignmentId"' in q
        assert hit["Reward"] == "0.50" and hit["MaxAssignments"] == 3 and hit["HITStatus"] == "Assignable"
        assert hit["QualificationRequirements"][0]["QualificationTypeId"] == MASTERS_QUALIFICATION["sandbox"]
        views = parse_question_html(q)
        assert [v.qid for v in views] == [f"q{k:02d}" for k in range(len(views))]
        for v in views:  # one presigned GET URL of the moto bucket a question
            assert v.image_url.startswith(s3_endpoint) and "Signature=" in v.image_url
        assert q.count("<img ") == len(views) and hit["Title"].endswith(f"({len(views)} quick image comparisons)")
    batch = requester._read_json_dir(run, "batches")[0]
    for hit in batch["hits"]:
        controls = [q for q in hit["questions"] if q["kind"] == "control"]
        assert len(controls) == 4 and sorted(q["expected"] for q in controls) == ["left", "left", "right", "right"]
        for c in controls:  # clear-cut by the oracle, and the expected side is the nearer one
            d = ENV.oracle_distance(np.array([c["left_state"], c["right_state"]]), np.array([c["goal"]] * 2))
            assert abs(d[0] - d[1]) >= 0.3 and ("left" if d[0] < d[1] else "right") == c["expected"]
    positions = [k for hit in batch["hits"] for k, q in enumerate(hit["questions"]) if q["kind"] == "control"]
    assert positions != [0, 1, 2, 3] * 3  # shuffled in among the targets
    sides = [q["left"] for hit in batch["hits"] for q in hit["questions"] if q["kind"] == "target"]
    assert 0 < sides.count("i") < len(sides)
    # launching the same request again creates nothing twice
    assert requester.launch_batch(run, "req-0", make_pairs(20), np.random.default_rng(5)) == hit_ids
    assert len(mturk.backend.hits) == 3
    assert requester.costs(run) == {"committed_usd": pytest.approx(3 * 3 * 0.63), "spent_usd": 0.0}


def test_budget_cap_is_enforced_before_any_hit_is_created(s3_endpoint, mturk):
    store, run, requester = setup(s3_endpoint, mturk, MTurkConfig(assignments_per_hit=3, budget_usd=2.0))
    with pytest.raises(BudgetExceeded, match=r"2 HITs of 3 assignments cost \$3\.78 .* budget cap of \$2\.00"):
        requester.launch_batch(run, "req-0", make_pairs(16), np.random.default_rng(0))
    assert mturk.backend.hits == {} and requester.created_hits(run) == []
    requester.launch_batch(run, "req-1", make_pairs(8, request_id="req-1"), np.random.default_rng(0))  # $1.89 fits
    with pytest.raises(BudgetExceeded, match=r"\$1\.89 committed"):
        requester.launch_batch(run, "req-2", make_pairs(8, request_id="req-2"), np.random.default_rng(0))
    assert len(mturk.backend.hits) == 1
    # through the LabelSource interface the refusal is raised as a RequestRefused (label_request records it)
    with pytest.raises(RequestRefused, match="budget cap"):
        MTurkLabelSource(requester, np.random.default_rng(0)).request(run, "req-3", make_pairs(8, request_id="req-3"))
    assert len(mturk.backend.hits) == 1
    # the account's balance is checked too
    poor = LocalMTurkServer(MTurkBackend(balance_usd="1.00")).start()
    try:
        _, run2, req2 = setup(s3_endpoint, poor, MTurkConfig(assignments_per_hit=3))
        with pytest.raises(BudgetExceeded, match=r"account \(sandbox\) holds \$1\.00"):
            req2.launch_batch(run2, "req-0", make_pairs(8), np.random.default_rng(0))
    finally:
        poor.stop()


# ---- the round trip --------------------------------------------------------------------
def _check_round_trip(run, requester, mturk):
    reviews = requester.read_reviews(run).set_index("assignment_id")
    backend = mturk.backend
    assert len(reviews) == 9  # 3 HITs x 3 assignments, each reviewed once
    for aid, r in reviews.iterrows():
        a = backend.assignments[aid]
        assert a.status == ("Approved" if r["decision"] == "accept" else "Rejected")
        if r["decision"] == "reject":
            assert a.feedback == r["feedback"]
        kind = r["worker_id"]
        if kind.startswith("ASPAMMERLEFT"):  # 2 of the 4 controls expect "right"
            assert r["decision"] == "reject" and r["control_wrong"] == 2 and "check questions" in r["feedback"]
        if kind.startswith("AQUITTER"):
            assert r["decision"] == "reject" and r["missing"] == 6 and "unanswered" in r["feedback"]
        if kind.startswith("ACAREFUL"):
            assert r["decision"] == "accept" and r["control_wrong"] <= 1
        if r["decision"] == "accept":
            assert r["missing"] == 0 and r["control_wrong"] <= 1 and r["control_unknown"] <= 1
    labels = run.read_labels()
    accepted = reviews.index[reviews["decision"] == "accept"]
    assert labels["label_id"].is_unique and len(labels) == 8 * len(accepted)
    assert set(labels["assignment_id"]) == set(accepted)
    for aid in accepted:  # one label per target question: "<assignment id>:<question id>"
        own = labels[labels["assignment_id"] == aid]
        assert len(own) == 8 and all(lid.startswith(f"{aid}:q") for lid in own["label_id"])
    assert set(labels["source"]) == {"mturk"} and set(labels["answer"]) <= {"i", "j", "unknown"}
    s_i, s_j, goal, y = labels_to_arrays(labels)
    truth = ENV.oracle_distance(s_i, goal) < ENV.oracle_distance(s_j, goal)
    assert np.mean(truth == (y == 1)) > 0.9  # spammers filtered out, careful workers kept
    return reviews, labels


def test_round_trip_with_spammers_and_quitters(s3_endpoint, mturk):
    store, run, requester = setup(s3_endpoint, mturk)
    hit_ids = launch_and_work(run, requester, store, mturk)
    statuses = {mturk_client(mturk.url).get_hit(HITId=h)["HIT"]["HITStatus"] for h in hit_ids}
    assert statuses == {"Reviewable"}
    report = requester.harvest(run)
    reviews, labels = _check_round_trip(run, requester, mturk)
    n_acc = int((reviews["decision"] == "accept").sum())
    assert report.new_labels == len(labels) and report.accepted_assignments == n_acc
    assert report.rejected_assignments == 9 - n_acc
    assert report.spent_usd == pytest.approx(0.63 * n_acc)
    assert requester.costs(run) == {"committed_usd": pytest.approx(9 * 0.63), "spent_usd": pytest.approx(0.63 * n_acc)}
    # a second harvest brings nothing new and calls no approve / reject
    calls = len(mturk.backend.calls)
    again = requester.harvest(run)
    assert again.new_labels == 0 and again.accepted_assignments == 0 and len(run.read_labels()) == len(labels)
    assert not {"ApproveAssignment", "RejectAssignment"} & set(mturk.backend.calls[calls:])
    # per-worker statistics in the run store
    stats = parquet_bytes_to_df(store.get_bytes(f"{run.base}/mturk/workers.parquet")).set_index("worker_id")
    assert stats["assignments"].sum() == 9
    for w, row in stats.iterrows():
        mine = reviews[reviews["worker_id"] == w]
        assert row["control_correct"] == mine["control_correct"].sum()
        assert row["control_accuracy"] == pytest.approx(mine["control_correct"].sum() / (4 * len(mine)))
    if "ASPAMMERLEFT000" in stats.index:
        assert stats.loc["ASPAMMERLEFT000", "control_accuracy"] == 0.5


def dying_client(endpoint: str, method: str, fail_on: int):
    """A boto3 mturk client whose ``fail_on``-th call of ``method`` raises (the harvest
    dies there): a botocore ``before-call`` hook, so calls made by paginators count too."""
    client = mturk_client(endpoint)
    operation = client.meta.method_to_api_mapping[method]
    count = [0]

    def die(**kwargs):
        count[0] += 1
        if count[0] == fail_on:
            raise RuntimeError("injected: the harvest process died here")

    client.meta.events.register(f"before-call.mturk.{operation}", die)
    return client


@pytest.mark.parametrize("method,fail_on", [("approve_assignment", 3), ("reject_assignment", 1),
                                            ("list_assignments_for_hit", 2)])
def test_harvest_killed_half_way_then_again_stores_every_answer_once(s3_endpoint, mturk, method, fail_on):
    store = s3_store(s3_endpoint)
    run = RunStore(store, "mturk-run")
    config = MTurkConfig(assignments_per_hit=3, budget_usd=50.0)
    real = mturk_client(mturk.url)
    dying = MTurkRequester(dying_client(mturk.url, method, fail_on), ENV, config, store)
    launch_and_work(run, dying, store, mturk)
    with pytest.raises(RuntimeError, match="injected"):
        dying.harvest(run)
    partial = run.read_labels()
    # labels come before approvals: every approved assignment already has its labels
    approved = [a.assignment_id for a in mturk.backend.assignments.values() if a.status == "Approved"]
    assert set(approved) <= set(partial["assignment_id"])
    MTurkRequester(real, ENV, config, store).harvest(run)
    MTurkRequester(real, ENV, config, store).harvest(run)
    _check_round_trip(run, MTurkRequester(real, ENV, config, store), mturk)
    assert all(a.status != "Submitted" for a in mturk.backend.assignments.values())


def test_label_write_dies_before_approval(s3_endpoint, mturk, monkeypatch):
    store, run, requester = setup(s3_endpoint, mturk)
    launch_and_work(run, requester, store, mturk)
    real_write, calls = run.write_labels, []

    def dying_write(name, labels):
        calls.append(name)
        if len(calls) == 1:
            raise OSError("injected: disk full")
        return real_write(name, labels)
    monkeypatch.setattr(run, "write_labels", dying_write)
    with pytest.raises(OSError, match="injected"):
        requester.harvest(run)
    # labels could not be stored, so nothing was approved or rejected
    assert run.read_labels().empty
    assert all(a.status == "Submitted" for a in mturk.backend.assignments.values())
    monkeypatch.setattr(run, "write_labels", real_write)
    requester.harvest(run)
    _check_round_trip(run, requester, mturk)


def test_approve_and_discard_and_worker_blocks(s3_endpoint, mturk):
    config = MTurkConfig(assignments_per_hit=3, budget_usd=50.0, on_fail="approve", block_after_rejections=1)
    store, run, requester = setup(s3_endpoint, mturk, config)
    launch_and_work(run, requester, store, mturk, mix={"careful": 2, "spammer_left": 1})
    requester.harvest(run)
    reviews = requester.read_reviews(run)
    spam = reviews[reviews["worker_id"] == "ASPAMMERLEFT000"]
    assert set(spam["decision"]) == {"approve_discard"}
    assert all(mturk.backend.assignments[a].status == "Approved" for a in spam["assignment_id"])
    assert "ASPAMMERLEFT000" not in set(run.read_labels()["annotator"])
    # "approve" decisions do not count as rejections: nobody blocked
    assert mturk_client(mturk.url).list_worker_blocks()["WorkerBlocks"] == []

    config = MTurkConfig(assignments_per_hit=3, budget_usd=50.0, block_after_rejections=1)
    store, run, requester = setup(s3_endpoint, mturk, config)
    rng = np.random.default_rng(1)
    requester.launch_batch(run, "req-0", make_pairs(8, 1), rng)
    workers = make_workforce(ENV, StoreEyes(store), {"careful": 2, "spammer_left": 1}, rng)
    work_all(mturk.backend, workers, rng)
    report = requester.harvest(run)
    blocks = mturk_client(mturk.url).list_worker_blocks()["WorkerBlocks"]
    assert [b["WorkerId"] for b in blocks] == ["ASPAMMERLEFT000"] and "quality check" in blocks[0]["Reason"]
    assert any("blocked" in n for n in report.notes)
    requester.launch_batch(run, "req-1", make_pairs(8, 2, "req-1"), rng)
    new_hit = [h for h in mturk.backend.hit_order if mturk.backend.get_status(h) == "Assignable"][0]
    assert workers[2].work(mturk.backend, new_hit) is None  # the blocked worker cannot take it
    requester.harvest(run)
    assert len(mturk_client(mturk.url).list_worker_blocks()["WorkerBlocks"]) == 1  # not blocked twice


def test_listing_pages_through_more_than_100_assignments(s3_endpoint, mturk):
    config = MTurkConfig(assignments_per_hit=130, budget_usd=200.0)
    store, run, requester = setup(s3_endpoint, mturk, config)
    launch_and_work(run, requester, store, mturk, n_pairs=8, mix={"spammer_left": 130})
    requester.harvest(run)
    assert mturk.backend.calls.count("ListAssignmentsForHIT") == 2  # 100 + 30
    reviews = requester.read_reviews(run)
    assert len(reviews) == 130 and set(reviews["decision"]) == {"reject"}
    client = mturk_client(mturk.url)
    with pytest.raises(botocore.exceptions.ClientError, match="MaxResults must be <= 100"):
        client.list_assignments_for_hit(HITId=mturk.backend.hit_order[0], MaxResults=101)
    pages = list(client.get_paginator("list_assignments_for_hit").paginate(
        HITId=mturk.backend.hit_order[0], PaginationConfig={"PageSize": 40}))
    assert [p["NumResults"] for p in pages] == [40, 40, 40, 10]


def test_hit_and_worker_block_listings_page_through_with_the_paginator(s3_endpoint, mturk):
    """More than 100 HITs and worker blocks: the HIT created before a crash is found on the
    second ListHITs page, the offender already blocked on the second ListWorkerBlocks page."""
    client = mturk_client(mturk.url)
    question = wrap_html_question("<!DOCTYPE html><html><body>another requester's HIT</body></html>")
    for k in range(120):
        client.create_hit(MaxAssignments=1, LifetimeInSeconds=600, AssignmentDurationInSeconds=60, Reward="0.01",
                          Title=f"other {k}", Description="not ours", Question=question)
    for k in range(110):
        client.create_worker_block(WorkerId=f"A{k:03d}", Reason="another requester's block")
    config = MTurkConfig(assignments_per_hit=3, budget_usd=50.0, block_after_rejections=1)
    store, run, requester = setup(s3_endpoint, mturk, config)
    rng = np.random.default_rng(4)
    [hit_id] = requester.launch_batch(run, "req-0", make_pairs(8, 4), rng)
    assert mturk.backend.hit_order.index(hit_id) == 120  # on ListHITs' second page
    [record] = [k for k in store.list(f"{run.base}/mturk/hits/")]
    store.delete(record)  # as if the launch had died between CreateHIT and recording the HIT id
    calls = len(mturk.backend.calls)
    assert requester.launch_batch(run, "req-0", make_pairs(8, 4), rng) == [hit_id]
    assert mturk.backend.calls[calls:].count("ListHITs") == 2 and len(mturk.backend.hits) == 121

    work_all(mturk.backend, make_workforce(ENV, StoreEyes(store), {"careful": 2, "spammer_left": 1}, rng), rng)
    client.create_worker_block(WorkerId="ASPAMMERLEFT000", Reason="blocked before")  # sorts after A000..A109
    calls = len(mturk.backend.calls)
    report = requester.harvest(run)
    assert report.rejected_assignments == 1
    assert mturk.backend.calls[calls:].count("ListWorkerBlocks") == 2  # 100 + 11
    assert "CreateWorkerBlock" not in mturk.backend.calls[calls:]  # found blocked already, on page 2
    assert mturk.backend.blocks["ASPAMMERLEFT000"] == "blocked before"


def test_label_source_factory_and_proximity_training(s3_endpoint, mturk):
    import torch

    from gear_core.config import NetworkConfig, ProximityConfig
    from gear_core.proximity import ProximityModel, train_proximity

    store = s3_store(s3_endpoint)
    run = RunStore(store, "mturk-run")
    source = make_mturk_source(run, ENV, MTurkConfig(assignments_per_hit=2, budget_usd=100.0),
                               endpoint_url=mturk.url, client=mturk_client(mturk.url), rng=np.random.default_rng(0))
    assert isinstance(source, MTurkLabelSource)
    assert source.name == "mturk" and source.requester.config.endpoint == mturk.url
    pairs = make_pairs(120, 7)
    source.request(run, "req-0", pairs)  # returns at once; nobody has answered yet
    assert source.harvest(run).new_labels == 0
    rng = np.random.default_rng(3)
    work_all(mturk.backend, make_workforce(ENV, StoreEyes(store), {"careful": 4, "spammer_random": 1}, rng), rng)
    report = source.harvest(run)
    labels = run.read_labels()
    assert report.new_labels == len(labels) >= 8 * 20
    s_i, s_j, goal, y = labels_to_arrays(labels)
    cfg = ProximityConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), steps=200)
    torch.manual_seed(0)
    model = ProximityModel(ENV.spec_.state_low, ENV.spec_.state_high, cfg, seed=0)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    metrics = train_proximity(model, opt, s_i, s_j, goal, y, cfg, np.random.default_rng(0))
    assert metrics["proximity_labels"] == len(y)
    # the trained model orders fresh pairs like the oracle more often than chance
    test = np.random.default_rng(11).uniform(-0.55, 0.55, size=(400, 3, 2))
    pred = model.distance(test[:, 0], test[:, 2]) < model.distance(test[:, 1], test[:, 2])
    truth = ENV.oracle_distance(test[:, 0], test[:, 2]) < ENV.oracle_distance(test[:, 1], test[:, 2])
    assert np.mean(pred == truth) > 0.7


def test_no_credential_reaches_logs_params_or_storage(s3_endpoint, mturk, caplog):
    secret = "SECRETkey/ZZ9plural-Z-alpha-4242"
    key_id = "AKIAEXAMPLEKEYID0001"
    caplog.set_level(logging.DEBUG)
    store = s3_store(s3_endpoint, key_id=key_id, secret=secret)
    run = RunStore(store, "mturk-run")
    config = MTurkConfig(assignments_per_hit=3, budget_usd=50.0, aws_profile=None)
    requester = MTurkRequester(mturk_client(mturk.url, key_id=key_id, secret=secret), ENV, config, store)
    launch_and_work(run, requester, store, mturk)
    requester.harvest(run)
    assert len(run.read_labels()) > 0
    assert secret not in caplog.text and "SECRETkey" not in caplog.text
    assert "Authorization" not in caplog.text or secret not in caplog.text
    assert secret not in repr(config) and secret not in str(config.to_params())
    for key in store.list(""):
        assert secret.encode() not in store.get_bytes(key), key
    for hit_id in mturk.backend.hit_order:
        assert secret not in mturk.backend.question(hit_id)
    assert "ApproveAssignment" in mturk.backend.calls


def test_source_from_environment_variables(s3_endpoint, mturk, tmp_path, monkeypatch):
    from infra.blob_store import LocalBlobStore
    from infra.mturk_client import mturk_config_from_environment, mturk_source_from_environment

    cfg = mturk_config_from_environment({"GEAR_MTURK_BUDGET_USD": "12.5", "GEAR_MTURK_ASSIGNMENTS": "3",
                                         "GEAR_MTURK_MASTERS": "0"})
    assert (cfg.budget_usd, cfg.assignments_per_hit, cfg.use_masters, cfg.endpoint) == (12.5, 3, False, SANDBOX_ENDPOINT)
    with pytest.raises(ValueError, match="GEAR_MTURK_BUDGET_USD='lots'"):
        mturk_config_from_environment({"GEAR_MTURK_BUDGET_USD": "lots"})
    with pytest.raises(ValueError, match="production=True needs a positive budget_usd"):
        mturk_config_from_environment({"GEAR_MTURK_PRODUCTION": "1"})
    local_run = RunStore(LocalBlobStore(tmp_path), "local")
    with pytest.raises(ValueError, match="GEAR_MTURK_IMAGE_STORE"):
        mturk_source_from_environment(local_run, ENV, environ={"GEAR_MTURK_ENDPOINT": mturk.url})
    images = s3_store(s3_endpoint)
    environ = {"GEAR_MTURK_ENDPOINT": mturk.url, "GEAR_MTURK_IMAGE_STORE": f"s3://{images.bucket}/imgs",
               "GEAR_MTURK_S3_ENDPOINT": s3_endpoint}
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")  # boto3's own chain supplies credentials
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    source = mturk_source_from_environment(local_run, ENV, environ=environ)
    source.request(local_run, "req-0", make_pairs(8))
    assert len(mturk.backend.hits) == 1
    assert images.client.list_objects_v2(Bucket=images.bucket, Prefix="imgs/runs/local/images/")["KeyCount"] > 0


def test_auto_approval_and_abandoned_assignments(s3_endpoint):
    now = [1_000_000.0]
    with LocalMTurkServer(MTurkBackend(clock=lambda: now[0])) as server:
        config = MTurkConfig(assignments_per_hit=2, budget_usd=10.0, auto_approval_delay_s=3600,
                             assignment_duration_s=600)
        store, run, requester = setup(s3_endpoint, server, config)
        (hit_id,) = requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
        rng = np.random.default_rng(0)
        careful, spammer, slow = make_workforce(ENV, StoreEyes(store), {"careful": 1, "spammer_left": 1,
                                                                        "quitter": 1}, rng)
        server.backend.accept(hit_id, slow.worker_id)  # takes a slot and never submits
        careful.work(server.backend, hit_id)
        assert server.backend.get_status(hit_id) == "Unassignable"
        now[0] += 601  # the slow worker's deadline passes: the slot comes back
        assert server.backend.get_status(hit_id) == "Assignable"
        spammer.work(server.backend, hit_id)
        now[0] += 3601  # nobody reviewed in time: MTurk approves both on its own
        report = requester.harvest(run)
        reviews = requester.read_reviews(run).set_index("worker_id")
        assert reviews.loc[careful.worker_id, "decision"] == "accept"
        assert reviews.loc[spammer.worker_id, "decision"] == "approve_discard"  # paid already, answers unused
        assert report.new_labels == 8 and set(run.read_labels()["annotator"]) == {careful.worker_id}
        assert not {"ApproveAssignment", "RejectAssignment"} & set(server.backend.calls)
        assert requester.costs(run)["spent_usd"] == pytest.approx(2 * 0.63)
