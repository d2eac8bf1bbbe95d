"""Hostile or broken input never crashes a harvest or loses a label, and each case leaves
a recorded reason: malformed / truncated XML, DTDs, unknown question ids, duplicates,
answers after expiry, oversized fields, markup in free text, server faults."""

from __future__ import annotations

import json
import logging
import xml.etree.ElementTree as ET
from decimal import Decimal

import boto3
import botocore.config
import botocore.exceptions
import numpy as np
import pytest

from envs import make_env
from gear_testing.mturk_server import LocalMTurkServer, mturk_client
from gear_testing.s3_server import s3_store
from infra.mturk_client import MTurkConfig, MTurkRequester
from infra.mturk_protocol import (MAX_FREE_TEXT_CHARS, QuestionView, answers_xml, build_question_html,
                                  parse_answers, wrap_html_question)
from infra.shards import RunStore
from tests.test_mturk import make_pairs

logging.getLogger("werkzeug").setLevel(logging.ERROR)
ENV = make_env("four_rooms")


@pytest.fixture()
def world(s3_endpoint):
    """One HIT of 12 questions open for 40 assignments, nobody has answered yet."""
    with LocalMTurkServer() as server:
        store = s3_store(s3_endpoint)
        run = RunStore(store, "hostile")
        requester = MTurkRequester(mturk_client(server.url), ENV, MTurkConfig(assignments_per_hit=40, budget_usd=100),
                                   store)
        (hit_id,) = requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
        manifest = requester._read_json_dir(run, "batches")[0]["hits"][0]
        yield server, run, requester, hit_id, manifest


def correct_fields(manifest: dict) -> dict[str, str]:
    """What a perfect worker answers (controls as expected, targets by the oracle)."""
    out = {}
    for q in manifest["questions"]:
        if q["kind"] == "control":
            out[q["qid"]] = q["expected"]
        else:
            d = ENV.oracle_distance(np.array([q["left_state"], q["right_state"]]), np.array([q["goal"]] * 2))
            out[q["qid"]] = "left" if d[0] < d[1] else "right"
    return out




def test_every_hostile_submission_gets_a_recorded_reason_and_good_ones_survive(world):
    server, run, requester, hit_id, manifest = world
    good = correct_fields(manifest)
    valid = answers_xml(good)
    bomb = ('<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;">]>'
            '<QuestionFormAnswers><Answer><QuestionIdentifier>q00</QuestionIdentifier>'
            '<FreeText>&lol2;</FreeText></Answer></QuestionFormAnswers>')
    script = "<script>alert('x')</script><img src=x onerror=alert(1)>"
    cases = {
        "AGOOD1": valid,
        "ATRUNC": valid[: len(valid) // 2],
        "AGARBAGE": "\x00\x01 not xml at all \xff",
        "AEMPTY": "",
        "ADTD": bomb,
        "AROOT": "<html><body>hi</body></html>",
        "AUNKNOWNID": answers_xml({**good, "q99": "left", "evil": "right"}),
        "AONLYUNKNOWN": answers_xml({f"x{k}": "left" for k in range(12)}),
        "AREPEAT": valid.replace("</QuestionFormAnswers>",
                                 "<Answer><QuestionIdentifier>q00</QuestionIdentifier><FreeText>unknown</FreeText>"
                                 "</Answer></QuestionFormAnswers>"),
        "AHUGE": answers_xml({**good, "comment": "A" * 100_000}),
        "ALONGCOMMENT": answers_xml({**good, "comment": "B" * 5000}),
        "ASCRIPTCOMMENT": answers_xml({**good, "comment": script}),
        "ASCRIPTVALUE": answers_xml({**good, "q03": script}),
        "AGOOD2": valid,
    }
    ids = {w: server.backend.inject_assignment(hit_id, w, xml) for w, xml in cases.items()}
    dup = server.backend.inject_assignment(hit_id, "AGOOD1", valid)  # the same worker submits the HIT twice
    report = requester.harvest(run)  # must not raise
    by_id = {x["assignment_id"]: x for x in requester.read_reviews(run).to_dict("records")}
    r = {w: by_id[a] for w, a in ids.items()}
    assert len(requester.read_reviews(run)) == len(cases) + 1
    status = {w: server.backend.assignments[a].status for w, a in ids.items()}

    for w in ("AGOOD1", "AGOOD2", "AUNKNOWNID", "AREPEAT", "ALONGCOMMENT", "ASCRIPTCOMMENT"):
        assert r[w]["decision"] == "accept" and status[w] == "Approved", w
    assert "malformed or truncated" in r["ATRUNC"]["reason"]
    assert "malformed or truncated" in r["AGARBAGE"]["reason"]
    assert r["AEMPTY"]["reason"] == "answer is empty"
    assert "DTD" in r["ADTD"]["reason"]
    assert "not QuestionFormAnswers" in r["AROOT"]["reason"]
    assert "bytes, more than the 65536 accepted" in r["AHUGE"]["reason"]
    for w in ("ATRUNC", "AGARBAGE", "AEMPTY", "ADTD", "AROOT", "AHUGE"):  # the default rule: approve and discard
        assert r[w]["decision"] == "approve_discard" and status[w] == "Approved", w
        assert "could not be read, which may be our fault" in server.backend.assignments[ids[w]].feedback
        assert "approved and paid, but its answers are not used" in server.backend.assignments[ids[w]].feedback
    assert any("unknown question id 'q99'" in p for p in r["AUNKNOWNID"]["problems"])
    assert any("'evil'" in p for p in r["AUNKNOWNID"]["problems"])
    assert r["AONLYUNKNOWN"]["decision"] == "reject" and r["AONLYUNKNOWN"]["missing"] == 12
    assert "unanswered" in server.backend.assignments[ids["AONLYUNKNOWN"]].feedback
    assert any("answered more than once" in p for p in r["AREPEAT"]["problems"])
    assert len(r["ALONGCOMMENT"]["comment"]) == MAX_FREE_TEXT_CHARS
    assert any("cut to 500" in p for p in r["ALONGCOMMENT"]["problems"])
    assert r["ASCRIPTCOMMENT"]["comment"] == script  # kept as inert text, never as markup
    assert r["ASCRIPTVALUE"]["decision"] == "reject" and any("q03" in p for p in r["ASCRIPTVALUE"]["problems"])
    dup_review = requester.read_reviews(run).set_index("assignment_id").loc[dup]
    assert dup_review["decision"] == "duplicate" and server.backend.assignments[dup].status == "Rejected"
    assert "already submitted" in dup_review["feedback"]

    labels = run.read_labels()
    accepted = [ids[w] for w in ("AGOOD1", "AGOOD2", "AUNKNOWNID", "AREPEAT", "ALONGCOMMENT", "ASCRIPTCOMMENT")]
    assert sorted(set(labels["assignment_id"])) == sorted(accepted) and len(labels) == 8 * len(accepted)
    assert labels["label_id"].is_unique
    assert not labels.astype(str).apply(lambda col: col.str.contains("script")).any().any()
    repeat = labels[labels["assignment_id"] == ids["AREPEAT"]]  # the first answer to q00 counted
    assert len(repeat) == 8
    assert len([n for n in report.notes if "assignment" in n]) >= 10
    # and again: nothing new, nothing raised
    assert requester.harvest(run).new_labels == 0 and len(run.read_labels()) == len(labels)


def test_answers_after_expiry_and_listing_repeats_and_missing_hits(world):
    server, run, requester, hit_id, manifest = world
    client = mturk_client(server.url)
    valid = answers_xml(correct_fields(manifest))
    on_time = server.backend.inject_assignment(hit_id, "AONTIME", valid)
    client.update_expiration_for_hit(HITId=hit_id, ExpireAt=0)  # expire the HIT now
    assert client.get_hit(HITId=hit_id)["HIT"]["HITStatus"] == "Reviewable"
    assert server.backend.assignable_hits() == []
    late = server.backend.inject_assignment(hit_id, "ALATE", valid, submit_time=server.backend.clock() + 60)
    # a record for a HIT that MTurk does not know (deleted by hand, other account...)
    run.store.put_bytes(f"{run.base}/mturk/hits/ghost.json", json.dumps(
        {"hit_key": manifest["hit_key"], "hit_id": "GHOSTHIT", "request_id": "req-0", "reward": "0.50",
         "max_assignments": 1}).encode())

    class RepeatingClient:  # every listing page comes back twice (an overlapping page)
        def __init__(self, inner):
            self._inner = inner

        def __getattr__(self, name):
            return getattr(self._inner, name)

        def list_assignments_for_hit(self, **kw):
            resp = self._inner.list_assignments_for_hit(**kw)
            resp["Assignments"] = resp["Assignments"] * 2
            return resp

    requester.client = RepeatingClient(client)
    report = requester.harvest(run)
    reviews = requester.read_reviews(run).set_index("assignment_id")
    assert reviews.loc[on_time, "decision"] == "accept" and reviews.loc[late, "decision"] == "accept"
    assert "submitted after the HIT had expired" in reviews.loc[late, "problems"]
    assert reviews.loc[on_time, "problems"] == []
    assert any("GHOSTHIT" in n and "could not be listed" in n for n in report.notes)
    labels = run.read_labels()
    assert len(labels) == 16 and labels["label_id"].is_unique
    assert run.store.exists(f"{run.base}/mturk/done/{hit_id}")  # expired and fully reviewed: closed


def test_a_server_fault_is_noted_and_retried_next_harvest(world, monkeypatch):
    server, run, requester, hit_id, manifest = world
    server.backend.inject_assignment(hit_id, "AA", answers_xml(correct_fields(manifest)))
    requester.client = boto3.client("mturk", endpoint_url=server.url, region_name="us-east-1",
                                    aws_access_key_id="testing", aws_secret_access_key="testing",
                                    config=botocore.config.Config(retries={"max_attempts": 1, "mode": "standard"}))

    def broken(req):
        raise KeyError("boom")
    monkeypatch.setattr(server.backend, "op_ListAssignmentsForHIT", broken)
    with pytest.raises(botocore.exceptions.ClientError) as info:
        requester.client.list_assignments_for_hit(HITId=hit_id)
    assert info.value.response["Error"]["Code"] == "ServiceFault"
    report = requester.harvest(run)
    assert report.new_labels == 0 and any("could not be listed" in n for n in report.notes)
    monkeypatch.undo()
    assert requester.harvest(run).new_labels == 8


def test_server_validates_shapes_and_speaks_the_error_protocol(world):
    server, run, requester, hit_id, manifest = world
    client = mturk_client(server.url)
    q = client.get_hit(HITId=hit_id)["HIT"]["Question"]
    with pytest.raises(client.exceptions.RequestError, match="does not exist"):
        client.get_hit(HITId="NOPE")
    with pytest.raises(client.exceptions.RequestError, match="Reward 'fifty'"):
        client.create_hit(LifetimeInSeconds=600, AssignmentDurationInSeconds=600, Reward="fifty", Title="t",
                          Description="d", Question=q)
    with pytest.raises(client.exceptions.RequestError, match="65535"):
        client.create_hit(LifetimeInSeconds=600, AssignmentDurationInSeconds=600, Reward="0.50", Title="t",
                          Description="d", Question=q + " " * 70000)
    with pytest.raises(client.exceptions.RequestError, match="AssignmentDurationInSeconds must be between"):
        client.create_hit(LifetimeInSeconds=600, AssignmentDurationInSeconds=10, Reward="0.50", Title="t",
                          Description="d", Question=q)
    with pytest.raises(client.exceptions.RequestError, match="Member must not be null"):
        _raw_call(server.url, "RejectAssignment", {"AssignmentId": "X"})  # RequesterFeedback missing
    with pytest.raises(client.exceptions.RequestError, match="status of: Submitted"):
        a = server.backend.inject_assignment(hit_id, "AX", "<x/>")
        client.approve_assignment(AssignmentId=a)
        client.reject_assignment(AssignmentId=a, RequesterFeedback="no")
    # an approved assignment approved again: the client's harvest tolerates it (covered in test_mturk)
    type_id = client.create_hit_type(AssignmentDurationInSeconds=600, Reward="0.10", Title="tt",
                                     Description="dd")["HITTypeId"]
    hit2 = client.create_hit_with_hit_type(HITTypeId=type_id, MaxAssignments=1, LifetimeInSeconds=60, Question=q)
    assert hit2["HIT"]["Reward"] == "0.10" and hit2["HIT"]["HITStatus"] == "Assignable"
    with pytest.raises(client.exceptions.RequestError, match="InvalidHITState|state 'Assignable'"):
        client.delete_hit(HITId=hit2["HIT"]["HITId"])
    client.update_expiration_for_hit(HITId=hit2["HIT"]["HITId"], ExpireAt=0)
    client.delete_hit(HITId=hit2["HIT"]["HITId"])
    assert hit2["HIT"]["HITId"] not in {h["HITId"] for h in client.list_hits(MaxResults=100)["HITs"]}
    balance = client.get_account_balance()["AvailableBalance"]
    # MTurk's fees: 40 assignments at $0.50 with Masters: $0.50 + 40% ($0.20) + 5% ($0.025 -> $0.03) = $0.73
    # each; the second HIT, 1 assignment at $0.10, no Masters: $0.10 + 20% ($0.02) = $0.12
    assert balance == f"{Decimal('10000') - 40 * Decimal('0.73') - Decimal('0.12'):.2f}" == "9970.68"


def _raw_call(url: str, op: str, body: dict):
    """A hand-made signed request (what a client skipping botocore's validation sends)."""
    import urllib.error
    import urllib.request

    from botocore.auth import SigV4Auth
    from botocore.awsrequest import AWSRequest

    creds = boto3.session.Session(aws_access_key_id="testing", aws_secret_access_key="testing").get_credentials()
    req = AWSRequest("POST", url + "/", data=json.dumps(body).encode(), headers={
        "X-Amz-Target": f"MTurkRequesterServiceV20170117.{op}", "Content-Type": "application/x-amz-json-1.1"})
    SigV4Auth(creds, "mturk-requester", "us-east-1").add_auth(req)
    http_req = urllib.request.Request(url + "/", data=req.body, headers=dict(req.headers), method="POST")
    try:
        urllib.request.urlopen(http_req, timeout=5)
    except urllib.error.HTTPError as exc:
        payload = json.loads(exc.read())
        assert exc.code == 400 and payload["__type"] == "RequestError"
        client = mturk_client(url)
        raise client.exceptions.RequestError({"Error": {"Code": payload["__type"], "Message": payload["Message"]}},
                                             op)
    raise AssertionError("the server accepted a request missing a required member")


def test_markup_text_inside_an_answer_parses_and_a_real_dtd_is_refused():
    """defusedxml refuses declarations, not text: a comment that mentions '<!DOCTYPE'
    (escaped, as MTurk writes form fields; or in a CDATA section) is a valid answer."""
    qids = {f"q{k:02d}" for k in range(12)}
    fields = {q: "right" for q in sorted(qids)}
    comment = '<!DOCTYPE html> <!ENTITY x "y"> &x; <!-- hi -->'
    parsed = parse_answers(answers_xml({**fields, "comment": comment}), qids)
    assert parsed.readable and parsed.answers == fields and parsed.free_text["comment"] == comment
    assert "&lt;!DOCTYPE html&gt;" in answers_xml({"comment": comment})  # what goes over the wire
    cdata = answers_xml(fields).replace("</QuestionFormAnswers>", "<Answer><QuestionIdentifier>comment"
                                        "</QuestionIdentifier><FreeText><![CDATA[<!DOCTYPE a [<!ENTITY b 'c'>]>]]>"
                                        "</FreeText></Answer></QuestionFormAnswers>")
    parsed = parse_answers(cdata, qids)
    assert parsed.answers == fields and parsed.free_text["comment"] == "<!DOCTYPE a [<!ENTITY b 'c'>]>"

    body = answers_xml(fields).split("?>", 1)[1]
    declared = {
        "plain doctype": "<!DOCTYPE QuestionFormAnswers>" + body,
        "internal entity": '<!DOCTYPE q [<!ENTITY e "left">]>' + body.replace(">right<", ">&e;<", 1),
        "external entity": '<!DOCTYPE q [<!ENTITY e SYSTEM "file:///etc/passwd">]>' + body.replace(">right<", ">&e;<", 1),
        "external dtd": '<!DOCTYPE q SYSTEM "http://127.0.0.1:9/q.dtd">' + body,
    }
    for name, text in declared.items():
        parsed = parse_answers(text, qids)
        assert not parsed.readable and parsed.answers == {}, name
        assert parsed.reason == ("answer XML declares a DTD (<!DOCTYPE ...>), which is not accepted: "
                                 "send a QuestionFormAnswers document without one"), name
    undeclared = parse_answers(body.replace(">right<", ">&e;<", 1), qids)  # an entity never declared
    assert "malformed" in undeclared.reason and "undefined entity" in undeclared.reason


def test_parse_answers_never_raises_on_mutated_input():
    rng = np.random.default_rng(0)
    qids = {f"q{k:02d}" for k in range(12)}
    valid = answers_xml({q: "left" for q in sorted(qids)})
    assert parse_answers(valid, qids).answers == {q: "left" for q in qids}
    for kind in (None, 17, b"<bytes/>", ["x"]):
        assert parse_answers(kind, qids).reason  # not a string: a reason, no exception
    alphabet = list("<>/&;\"'=!?[]x \x00\n") + ["]]>", "<!--", "&#0;", "&#xFFFF;", "\ud800"]
    for _ in range(400):
        text = list(valid)
        for _ in range(int(rng.integers(1, 6))):
            pos = int(rng.integers(0, len(text)))
            op = rng.integers(0, 3)
            if op == 0:
                del text[pos]
            elif op == 1:
                text.insert(pos, str(rng.choice(alphabet)))
            else:
                text = text[:pos]
        result = parse_answers("".join(text), qids)
        assert result.readable or result.reason
        assert set(result.answers) <= qids and set(result.answers.values()) <= {"left", "right", "unknown"}


def test_question_page_escapes_everything_it_embeds():
    evil = 'x" onload="alert(1)'
    urls = (f"https://h/{evil}/g.png", f"https://h/l.png?a=1&b={evil}", "https://h/r.png]]>")
    views = [QuestionView(f"q{k:02d}", urls[k % 3]) for k in range(12)]
    page = build_question_html(views, title="<script>alert('t')</script>")
    assert "<script>alert('t')</script>" not in page and "&lt;script&gt;" in page
    assert 'onload="alert(1)' not in page and "&quot; onload=&quot;" in page
    doc = wrap_html_question(page)
    root = ET.fromstring(doc)  # still well-formed XML despite the "]]>" in a URL
    content = next(el.text for el in root.iter() if el.tag.endswith("HTMLContent"))
    assert content.strip() == page.strip()
    with pytest.raises(ValueError, match="question id 'bad id'"):
        build_question_html([QuestionView("bad id", "a")], "t")
    with pytest.raises(ValueError, match="Question XML is .* at most 65535"):
        wrap_html_question(build_question_html(
            [QuestionView(f"q{k:02d}", "https://h/" + "a" * 2000) for k in range(40)], "t"))
