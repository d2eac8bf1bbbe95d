"""Fair to workers: an answer that cannot be read is approved and discarded by default
(the fault may be ours or MTurk's) or rejected when configured; a comment that mentions
"<!DOCTYPE" is text, not a document type, and is accepted; a WorkerId that is not an
MTurk WorkerId is skipped with a record and never stops this or a later harvest."""

from __future__ import annotations

import json

import pytest

from infra.mturk_client import MTurkRequester, mturk_config_from_environment
from infra.mturk_protocol import answers_xml, parse_answers
from infra.shards import parquet_bytes_to_df
from tests.test_mturk import ENV
from tests.test_mturk_hostile import correct_fields, world  # noqa: F401  (world: a fixture)


@pytest.fixture()
def hit(world):
    """One HIT of 12 questions open for 40 assignments (test_mturk_hostile's)."""
    return world


def test_an_unreadable_answer_is_approved_and_discarded_by_default_or_rejected_by_rule(hit):
    server, run, requester, hit_id, manifest = hit
    truncated = answers_xml(correct_fields(manifest))[:200]
    paid = server.backend.inject_assignment(hit_id, "APAID1", truncated)
    requester.harvest(run)
    review = requester.read_reviews(run).set_index("assignment_id").loc[paid]
    assert review["decision"] == "approve_discard" and "malformed or truncated" in review["reason"]
    assert server.backend.assignments[paid].status == "Approved"
    assert server.backend.assignments[paid].feedback.startswith(
        "Your submission could not be read, which may be our fault or MTurk's: it is approved and paid, "
        "but its answers are not used. (answer XML is malformed or truncated")
    assert len(run.read_labels()) == 0  # discarded: nothing of it is trained on
    assert requester.costs(run)["spent_usd"] == pytest.approx(0.73)  # paid: $0.50 + 40% + 5% Masters

    strict = MTurkRequester(requester.client, ENV, mturk_config_from_environment(
        {"GEAR_MTURK_UNREADABLE": "reject", "GEAR_MTURK_ASSIGNMENTS": "40", "GEAR_MTURK_BUDGET_USD": "100"}),
        requester.image_store)
    assert strict.config.on_unreadable == "reject" and strict.config.on_fail == "reject"
    rejected = server.backend.inject_assignment(hit_id, "AREJECTED1", "")
    strict.harvest(run)
    review = strict.read_reviews(run).set_index("assignment_id").loc[rejected]
    assert review["decision"] == "reject" and review["reason"] == "answer is empty"
    assert server.backend.assignments[rejected].status == "Rejected"
    assert server.backend.assignments[rejected].feedback == (
        "Your submission could not be read, so it cannot be accepted. (answer is empty)")
    # the rule is for answers that cannot be read: one that was read and failed the check follows on_fail
    spam = server.backend.inject_assignment(hit_id, "ASPAM1", answers_xml({q["qid"]: "left" for q in manifest["questions"]}))
    requester.harvest(run)
    assert requester.read_reviews(run).set_index("assignment_id").loc[spam, "decision"] == "reject"


def test_a_comment_that_mentions_doctype_is_read_and_accepted(hit):
    server, run, requester, hit_id, manifest = hit
    fields = correct_fields(manifest)
    comment = '<!DOCTYPE html> looked broken for me <!ENTITY x "y"> &x;'
    escaped = server.backend.inject_assignment(hit_id, "ACOMMENT1", answers_xml({**fields, "comment": comment}))
    cdata = answers_xml(fields).replace(
        "</QuestionFormAnswers>", "<Answer><QuestionIdentifier>comment</QuestionIdentifier><FreeText><![CDATA["
        "<!DOCTYPE a [<!ENTITY b 'c'>]>]]></FreeText></Answer></QuestionFormAnswers>")
    in_cdata = server.backend.inject_assignment(hit_id, "ACOMMENT2", cdata)
    declared = server.backend.inject_assignment(hit_id, "ADECLARED1", "<!DOCTYPE QuestionFormAnswers>"
                                                + answers_xml(fields).split("?>", 1)[1])
    report = requester.harvest(run)
    reviews = requester.read_reviews(run).set_index("assignment_id")
    for aid, text in ((escaped, comment), (in_cdata, "<!DOCTYPE a [<!ENTITY b 'c'>]>")):
        assert reviews.loc[aid, "decision"] == "accept" and reviews.loc[aid, "comment"] == text
        assert server.backend.assignments[aid].status == "Approved"
    assert report.new_labels == 16 and set(run.read_labels()["assignment_id"]) == {escaped, in_cdata}
    # a real document type declaration is the document's structure: refused by defusedxml, paid by the default rule
    assert "declares a DTD" in reviews.loc[declared, "reason"] and reviews.loc[declared, "decision"] == "approve_discard"
    assert not parse_answers("<!DOCTYPE q>" + answers_xml(fields).split("?>", 1)[1], set(fields)).readable


BAD_WORKER_IDS = {
    "unencodable": "A\ud800BAD",      # a lone surrogate: no UTF-8 for it (Parquet, JSON to disk...)
    "lower case": "a1b2c3d4",
    "not A first": "WGOOD1",
    "too long": "A" + "B" * 64,        # 65 characters; MTurk's are at most 64
    "empty": "",
    "markup": "A<script>",
}


def test_bad_worker_ids_are_skipped_with_a_record_and_never_stop_a_harvest(hit):
    server, run, requester, hit_id, manifest = hit
    valid = answers_xml(correct_fields(manifest))
    good = server.backend.inject_assignment(hit_id, "A1GOOD2WORKER3", valid)
    bad = {name: server.backend.inject_assignment(hit_id, wid, valid) for name, wid in BAD_WORKER_IDS.items()}
    # a review stored by an older version with an unencodable worker id must not break the worker statistics
    run.store.put_bytes(f"{run.base}/mturk/reviews/legacy.json", json.dumps({"reviews": [{
        "assignment_id": "LEGACY1", "hit_id": hit_id, "worker_id": "A\udcffOLD", "decision": "reject",
        "feedback": "", "reason": "", "problems": [], "comment": "", "answered": 12, "missing": 0,
        "control_correct": 0, "control_wrong": 4, "control_unknown": 0, "control_total": 4, "reward": "0.50",
        "status_seen": "Submitted"}]}).encode())
    report = requester.harvest(run)  # must not raise
    reviews = requester.read_reviews(run).set_index("assignment_id")
    assert reviews.loc[good, "decision"] == "accept" and server.backend.assignments[good].status == "Approved"
    for name, aid in bad.items():
        r = reviews.loc[aid]
        assert r["decision"] == "skipped" and r["worker_id"] == "", name
        assert "is not an MTurk WorkerId ('A' then uppercase letters and digits, 64 at most)" in r["reason"], name
        assert server.backend.assignments[aid].status == "Submitted", name  # left to MTurk's auto-approval
        assert any(aid in n and "WorkerId" in n for n in report.notes), name
    assert "'A\\ud800BAD'" in reviews.loc[bad["unencodable"], "reason"]  # shown escaped, never raw
    labels = run.read_labels()
    assert set(labels["assignment_id"]) == {good} and set(labels["annotator"]) == {"A1GOOD2WORKER3"}
    stats = parquet_bytes_to_df(run.store.get_bytes(f"{run.base}/mturk/workers.parquet"))
    assert list(stats["worker_id"]) == ["A1GOOD2WORKER3"]
    assert report.accepted_assignments == 1 and report.rejected_assignments == 0

    # later harvests go on: nothing new from the skipped ones, a new good answer is taken
    assert requester.harvest(run).new_labels == 0
    later = server.backend.inject_assignment(hit_id, "A9LATER", valid)
    assert requester.harvest(run).new_labels == 8
    assert requester.read_reviews(run).set_index("assignment_id").loc[later, "decision"] == "accept"
    assert len(requester.read_reviews(run)) == 1 + len(bad) + 1 + 1  # each assignment reviewed once (+ legacy)
