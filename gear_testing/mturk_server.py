"""A local HTTP server that speaks MTurk's requester API, for tests and offline runs.

It answers the unchanged boto3 ``mturk`` client: botocore's JSON 1.1 protocol, one
``POST /`` per call with ``X-Amz-Target: MTurkRequesterServiceV20170117.<Operation>``,
the same operation names, request and response shapes, errors as
``{"__type": "RequestError" | "ServiceFault", "Message": ..., "TurkErrorCode": ...}``
(HTTP 400 / 500), and ``MaxResults`` / ``NextToken`` paging. Every request is checked
against botocore's shipped service model (required members, types, lengths, ranges,
enums) before an operation runs, so a client that works here sends what MTurk accepts.

State lives in memory: HITs (Assignable / Unassignable / Reviewable, expiry), assignments
(Accepted -> Submitted -> Approved / Rejected, auto-approval, abandonment past the
deadline), worker blocks and the account balance: a HIT's rewards plus MTurk's fees are
committed when it is created, by MTurk's price list, computed here on its own (not by
the client's code it checks): 20% commission, 40% on a HIT of 10 or more assignments, at
least $0.01 an assignment, 5% more when the HIT requires the Masters qualification,
each rounded to the cent half up; a rejected assignment's share comes back.

Simulated workers use the Python worker-side API, which is not an AWS operation:
``assignable_hits``, ``accept``, ``submit``, and ``inject_assignment`` for tests that
need assignments MTurk itself would not produce (duplicates, late answers).

The server listens on 127.0.0.1 on an ephemeral port, in a daemon thread::

    with LocalMTurkServer() as server:
        client = mturk_client(server.url)  # boto3.client("mturk", endpoint_url=server.url, ...)

Request headers (which carry the SigV4 ``Authorization``) are never logged.
"""

from __future__ import annotations

import base64
import json
import logging
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from decimal import ROUND_HALF_UP, Decimal, InvalidOperation
from http.server import BaseHTTPRequestHandler
from typing import Any, Callable

from gear_testing.background_http import BackgroundHTTPServer
from gear_testing import FAKE_KEY_ID, FAKE_SECRET

log = logging.getLogger(__name__)

TARGET_PREFIX = "MTurkRequesterServiceV20170117."
MASTERS_IDS = ("2F1QJWKUDD8XADTFD2Q0G6UTO95ALH", "2ARFPLSP75KLA8M8DH1HTEQVJT3SY6")  # production, sandbox
MAX_BODY_BYTES = 2 * 1024 * 1024


class MTurkError(Exception):
    """An error the API returns: ``code`` is ``RequestError`` or ``ServiceFault``."""

    def __init__(self, message: str, code: str = "RequestError", turk_code: str = "AWS.MechanicalTurk.BadRequest") -> None:
        super().__init__(message)
        self.code = code
        self.turk_code = turk_code

    @property
    def status(self) -> int:
        return 500 if self.code == "ServiceFault" else 400


# ---- request validation against botocore's model -------------------------------------
def _service_model():
    import botocore.session

    return botocore.session.get_session().get_service_model("mturk")


def validate_shape(shape, value: Any, path: str = "") -> None:
    """Raise MTurkError when ``value`` does not fit the botocore ``shape``."""
    where = path or "request"
    t = shape.type_name
    meta = shape.metadata
    if t == "structure":
        if not isinstance(value, dict):
            raise MTurkError(f"{where} must be an object")
        for name in shape.required_members:
            if name not in value:
                raise MTurkError(f"Value null at '{path + '.' if path else ''}{name}' failed to satisfy constraint: Member must not be null")
        for key, item in value.items():
            if key not in shape.members:
                raise MTurkError(f"{where} has an unknown member {key!r}")
            validate_shape(shape.members[key], item, f"{path + '.' if path else ''}{key}")
    elif t == "list":
        if not isinstance(value, list):
            raise MTurkError(f"{where} must be a list")
        for k, item in enumerate(value):
            validate_shape(shape.member, item, f"{where}[{k}]")
    elif t == "string":
        if not isinstance(value, str):
            raise MTurkError(f"{where} must be a string")
        if "min" in meta and len(value) < meta["min"]:
            raise MTurkError(f"{where} must have length >= {meta['min']}")
        if "max" in meta and len(value) > meta["max"]:
            raise MTurkError(f"{where} must have length <= {meta['max']}")
        if shape.enum and value not in shape.enum:
            raise MTurkError(f"{where} {value!r} is not one of {list(shape.enum)}")
    elif t in ("integer", "long"):
        if not isinstance(value, int) or isinstance(value, bool):
            raise MTurkError(f"{where} must be an integer")
        if "min" in meta and value < meta["min"]:
            raise MTurkError(f"{where} must be >= {meta['min']}, got {value}")
        if "max" in meta and value > meta["max"]:
            raise MTurkError(f"{where} must be <= {meta['max']}, got {value}")
    elif t == "boolean":
        if not isinstance(value, bool):
            raise MTurkError(f"{where} must be a boolean")
    elif t == "timestamp":
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise MTurkError(f"{where} must be a timestamp (epoch seconds)")


# ---- in-memory state ----------------------------------------------------------------
@dataclass
class _Assignment:
    assignment_id: str
    hit_id: str
    worker_id: str
    accept_time: float
    deadline: float
    status: str = "Accepted"  # Accepted | Submitted | Approved | Rejected | Abandoned
    answer: str = ""
    submit_time: float | None = None
    auto_approval_time: float | None = None
    approval_time: float | None = None
    rejection_time: float | None = None
    feedback: str | None = None

    def to_api(self) -> dict:
        out = {"AssignmentId": self.assignment_id, "WorkerId": self.worker_id, "HITId": self.hit_id,
               "AssignmentStatus": self.status, "AcceptTime": self.accept_time, "Deadline": self.deadline,
               "Answer": self.answer}
        for key, value in (("SubmitTime", self.submit_time), ("AutoApprovalTime", self.auto_approval_time),
                           ("ApprovalTime", self.approval_time), ("RejectionTime", self.rejection_time),
                           ("RequesterFeedback", self.feedback)):
            if value is not None:
                out[key] = value
        return out


@dataclass
class _HIT:
    hit_id: str
    hit_type_id: str
    params: dict
    creation_time: float
    expiration: float
    assignments: list[_Assignment] = field(default_factory=list)
    disposed: bool = False


class MTurkBackend:
    """The state machine behind the server; ``clock`` returns epoch seconds."""

    def __init__(self, balance_usd: str = "10000.00", clock: Callable[[], float] = time.time) -> None:
        self.balance = Decimal(balance_usd)
        self.clock = clock
        self.hits: dict[str, _HIT] = {}
        self.hit_order: list[str] = []
        self.hit_types: dict[str, dict] = {}
        self.assignments: dict[str, _Assignment] = {}
        self.blocks: dict[str, str] = {}
        self.tokens: dict[str, str] = {}
        self.calls: list[str] = []
        self.lock = threading.RLock()

    # ---- time-driven transitions ----
    def _refresh(self, hit: _HIT) -> None:
        now = self.clock()
        for a in hit.assignments:
            if a.status == "Accepted" and now > a.deadline:
                a.status = "Abandoned"
            if a.status == "Submitted" and a.auto_approval_time is not None and now >= a.auto_approval_time:
                a.status, a.approval_time = "Approved", a.auto_approval_time

    def _counts(self, hit: _HIT) -> tuple[int, int, int]:
        pending = sum(a.status == "Accepted" for a in hit.assignments)
        done = sum(a.status in ("Submitted", "Approved", "Rejected") for a in hit.assignments)
        available = max(0, hit.params["MaxAssignments"] - pending - done)
        return pending, available, done

    def _status(self, hit: _HIT) -> str:
        if hit.disposed:
            return "Disposed"
        pending, available, done = self._counts(hit)
        expired = self.clock() >= hit.expiration
        if (expired or available == 0) and pending == 0:
            return "Reviewable"
        if expired or available == 0:
            return "Unassignable"
        return "Assignable"

    def _hit_api(self, hit: _HIT) -> dict:
        self._refresh(hit)
        p = hit.params
        pending, available, done = self._counts(hit)
        out = {"HITId": hit.hit_id, "HITTypeId": hit.hit_type_id, "HITGroupId": hit.hit_type_id,
               "CreationTime": hit.creation_time, "Title": p["Title"], "Description": p["Description"],
               "Question": p.get("Question", ""), "Keywords": p.get("Keywords", ""), "HITStatus": self._status(hit),
               "MaxAssignments": p["MaxAssignments"], "Reward": p["Reward"],
               "AutoApprovalDelayInSeconds": p["AutoApprovalDelayInSeconds"], "Expiration": hit.expiration,
               "AssignmentDurationInSeconds": p["AssignmentDurationInSeconds"],
               "QualificationRequirements": p.get("QualificationRequirements", []),
               "HITReviewStatus": "NotReviewed", "NumberOfAssignmentsPending": pending,
               "NumberOfAssignmentsAvailable": available, "NumberOfAssignmentsCompleted": done}
        if "RequesterAnnotation" in p:
            out["RequesterAnnotation"] = p["RequesterAnnotation"]
        return out

    def _hit(self, hit_id: str) -> _HIT:
        hit = self.hits.get(hit_id)
        if hit is None:
            raise MTurkError(f"Hit {hit_id} does not exist.", turk_code="AWS.MechanicalTurk.HITDoesNotExist")
        return hit

    def _assignment(self, assignment_id: str) -> _Assignment:
        a = self.assignments.get(assignment_id)
        if a is None:
            raise MTurkError(f"Assignment {assignment_id} does not exist.",
                             turk_code="AWS.MechanicalTurk.AssignmentDoesNotExist")
        self._refresh(self.hits[a.hit_id])
        return a

    # ---- requester operations ----
    def op_GetAccountBalance(self, req: dict) -> dict:
        return {"AvailableBalance": f"{self.balance:.2f}", "OnHoldBalance": "0.00"}

    def op_CreateHITType(self, req: dict) -> dict:
        _reward(req["Reward"])
        type_id = "HT" + uuid.uuid4().hex[:28].upper()
        self.hit_types[type_id] = {"AutoApprovalDelayInSeconds": 2592000, **req}
        return {"HITTypeId": type_id}

    def op_CreateHITWithHITType(self, req: dict) -> dict:
        hit_type = self.hit_types.get(req["HITTypeId"])
        if hit_type is None:
            raise MTurkError(f"HIT type {req['HITTypeId']} does not exist.")
        params = {**hit_type, **{k: v for k, v in req.items() if k != "HITTypeId"}}
        return self._create_hit(params, req["HITTypeId"])

    def op_CreateHIT(self, req: dict) -> dict:
        return self._create_hit({"AutoApprovalDelayInSeconds": 2592000, **req}, None)

    def _create_hit(self, params: dict, hit_type_id: str | None) -> dict:
        params.setdefault("MaxAssignments", 1)
        for key in ("LifetimeInSeconds", "AssignmentDurationInSeconds"):
            if not 30 <= params[key] <= 31536000:
                raise MTurkError(f"{key} must be between 30 and 31536000 seconds, got {params[key]}")
        if "Question" not in params and "HITLayoutId" not in params:
            raise MTurkError("Either Question or HITLayoutId must be given.")
        question = params.get("Question", "")
        if len(question.encode()) > 65535:
            raise MTurkError(f"Question XML is {len(question.encode())} bytes; the limit is 65535.")
        if question and "<HTMLQuestion" not in question and "<ExternalQuestion" not in question \
                and "<QuestionForm" not in question:
            raise MTurkError("The Question is not a QuestionForm, HTMLQuestion or ExternalQuestion document.")
        token = params.get("UniqueRequestToken")
        if token and token in self.tokens:
            raise MTurkError(f"The HIT with ID \"{self.tokens[token]}\" already exists for this UniqueRequestToken.",
                             turk_code="AWS.MechanicalTurk.HitAlreadyExists")
        cost = _assignment_cost(params) * params["MaxAssignments"]
        if cost > self.balance:
            raise MTurkError(f"This Requester has insufficient funds in their account to complete this transaction.",
                             turk_code="AWS.MechanicalTurk.InsufficientFunds")
        self.balance -= cost
        now = self.clock()
        hit_id = uuid.uuid4().hex[:30].upper()
        type_id = hit_type_id or "HT" + uuid.uuid5(uuid.NAMESPACE_OID, json.dumps(
            [params["Title"], params["Reward"], params["AssignmentDurationInSeconds"]])).hex[:28].upper()
        hit = _HIT(hit_id, type_id, params, now, now + params["LifetimeInSeconds"])
        self.hits[hit_id] = hit
        self.hit_order.append(hit_id)
        if token:
            self.tokens[token] = hit_id
        return {"HIT": self._hit_api(hit)}

    def op_GetHIT(self, req: dict) -> dict:
        return {"HIT": self._hit_api(self._hit(req["HITId"]))}

    def op_ListHITs(self, req: dict) -> dict:
        ids = [h for h in self.hit_order if not self.hits[h].disposed]
        page, token = _page(ids, req)
        out = {"NumResults": len(page), "HITs": [self._hit_api(self.hits[h]) for h in page]}
        if token:
            out["NextToken"] = token
        return out

    def op_ListAssignmentsForHIT(self, req: dict) -> dict:
        hit = self._hit(req["HITId"])
        self._refresh(hit)
        wanted = set(req.get("AssignmentStatuses") or ("Submitted", "Approved", "Rejected"))
        items = [a for a in hit.assignments if a.status in wanted]
        page, token = _page(items, req)
        out = {"NumResults": len(page), "Assignments": [a.to_api() for a in page]}
        if token:
            out["NextToken"] = token
        return out

    def op_GetAssignment(self, req: dict) -> dict:
        a = self._assignment(req["AssignmentId"])
        return {"Assignment": a.to_api(), "HIT": self._hit_api(self.hits[a.hit_id])}

    def op_ApproveAssignment(self, req: dict) -> dict:
        a = self._assignment(req["AssignmentId"])
        allowed = ("Submitted", "Rejected") if req.get("OverrideRejection") else ("Submitted",)
        if a.status not in allowed:
            raise MTurkError(f"This operation can be called with a status of: {', '.join(allowed)} "
                             f"(assignment {a.assignment_id} is {a.status})",
                             turk_code="AWS.MechanicalTurk.InvalidAssignmentState")
        a.status, a.approval_time, a.rejection_time = "Approved", self.clock(), None
        a.feedback = req.get("RequesterFeedback", a.feedback)
        return {}

    def op_RejectAssignment(self, req: dict) -> dict:
        a = self._assignment(req["AssignmentId"])
        if a.status != "Submitted":
            raise MTurkError(f"This operation can be called with a status of: Submitted "
                             f"(assignment {a.assignment_id} is {a.status})",
                             turk_code="AWS.MechanicalTurk.InvalidAssignmentState")
        a.status, a.rejection_time, a.feedback = "Rejected", self.clock(), req["RequesterFeedback"]
        hit = self.hits[a.hit_id]
        self.balance += _assignment_cost(hit.params)  # a rejected assignment is not paid
        return {}

    def op_UpdateExpirationForHIT(self, req: dict) -> dict:
        hit = self._hit(req["HITId"])
        hit.expiration = max(float(req["ExpireAt"]), self.clock())  # a time in the past expires it now
        return {}

    def op_DeleteHIT(self, req: dict) -> dict:
        hit = self._hit(req["HITId"])
        self._refresh(hit)
        if self._status(hit) != "Reviewable" or any(a.status == "Submitted" for a in hit.assignments):
            raise MTurkError(f"This HIT is currently in the state '{self._status(hit)}'. This operation can be "
                             "called with a status of: Reviewable with all assignments approved or rejected",
                             turk_code="AWS.MechanicalTurk.InvalidHITState")
        hit.disposed = True
        return {}

    def op_CreateWorkerBlock(self, req: dict) -> dict:
        self.blocks[req["WorkerId"]] = req["Reason"]
        return {}

    def op_DeleteWorkerBlock(self, req: dict) -> dict:
        self.blocks.pop(req["WorkerId"], None)
        return {}

    def op_ListWorkerBlocks(self, req: dict) -> dict:
        items = sorted(self.blocks.items())
        page, token = _page(items, req)
        out = {"NumResults": len(page), "WorkerBlocks": [{"WorkerId": w, "Reason": r} for w, r in page]}
        if token:
            out["NextToken"] = token
        return out

    # ---- worker-side API (Python, not AWS) ----
    def assignable_hits(self) -> list[dict]:
        with self.lock:
            return [self._hit_api(self.hits[h]) for h in self.hit_order
                    if self._status(self.hits[h]) == "Assignable"]

    def accept(self, hit_id: str, worker_id: str) -> str:
        """A worker takes one assignment of a HIT; returns its assignment id."""
        with self.lock:
            hit = self._hit(hit_id)
            self._refresh(hit)
            if worker_id in self.blocks:
                raise MTurkError(f"worker {worker_id} is blocked by this requester")
            if any(a.worker_id == worker_id and a.status != "Abandoned" for a in hit.assignments):
                raise MTurkError(f"worker {worker_id} has already worked on HIT {hit_id}")
            if self._status(hit) != "Assignable":
                raise MTurkError(f"HIT {hit_id} is {self._status(hit)}, not Assignable")
            now = self.clock()
            a = _Assignment(uuid.uuid4().hex[:30].upper(), hit_id, worker_id, now,
                            now + hit.params["AssignmentDurationInSeconds"])
            hit.assignments.append(a)
            self.assignments[a.assignment_id] = a
            return a.assignment_id

    def submit(self, assignment_id: str, answer_xml: str) -> None:
        """A worker submits the answer form (QuestionFormAnswers XML) of an accepted assignment."""
        with self.lock:
            a = self._assignment(assignment_id)
            if a.status != "Accepted":
                raise MTurkError(f"assignment {assignment_id} is {a.status}; only an accepted one can be submitted")
            self._set_submitted(a, answer_xml, self.clock())

    def inject_assignment(self, hit_id: str, worker_id: str, answer_xml: str, submit_time: float | None = None) -> str:
        """A submitted assignment added regardless of the HIT's state or the worker's history
        (what a buggy or hostile platform could hand back); for tests."""
        with self.lock:
            hit = self._hit(hit_id)
            t = self.clock() if submit_time is None else submit_time
            a = _Assignment(uuid.uuid4().hex[:30].upper(), hit_id, worker_id, t,
                            t + hit.params["AssignmentDurationInSeconds"])
            hit.assignments.append(a)
            self.assignments[a.assignment_id] = a
            self._set_submitted(a, answer_xml, t)
            return a.assignment_id

    def _set_submitted(self, a: _Assignment, answer_xml: str, t: float) -> None:
        hit = self.hits[a.hit_id]
        a.status, a.answer, a.submit_time = "Submitted", answer_xml, t
        a.auto_approval_time = t + hit.params["AutoApprovalDelayInSeconds"]

    def get_status(self, hit_id: str) -> str:
        with self.lock:
            hit = self._hit(hit_id)
            self._refresh(hit)
            return self._status(hit)

    def question(self, hit_id: str) -> str:
        with self.lock:
            return self._hit(hit_id).params.get("Question", "")

    # ---- dispatch ----
    def handle(self, operation: str, body: dict, model) -> dict:
        try:
            op_model = model.operation_model(operation)
        except Exception:
            raise MTurkError(f"Operation {operation!r} is not part of the MTurk API.", turk_code="UnknownOperation")
        handler = getattr(self, f"op_{operation}", None)
        if handler is None:
            raise MTurkError(f"Operation {operation} is not implemented by the local MTurk server.",
                             code="ServiceFault", turk_code="AWS.MechanicalTurk.NotImplemented")
        if op_model.input_shape is not None:
            validate_shape(op_model.input_shape, body)
        with self.lock:
            self.calls.append(operation)
            return handler(body)


def _reward(text: str) -> Decimal:
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise MTurkError(f"Reward {text!r} is not an amount of dollars such as '0.50'") from None
    if value < Decimal("0.01") or value != value.quantize(Decimal("0.01")):
        raise MTurkError(f"Reward {text!r} must be at least 0.01 dollars, in whole cents")
    return value


def _assignment_cost(params: dict) -> Decimal:
    """Reward plus MTurk's fees for one assignment of a HIT with these parameters."""
    reward = _reward(params["Reward"])
    rate = Decimal("0.40") if params["MaxAssignments"] >= 10 else Decimal("0.20")
    cents = lambda x: x.quantize(Decimal("0.01"), rounding=ROUND_HALF_UP)  # noqa: E731
    fee = max(Decimal("0.01"), cents(reward * rate))
    if any(q.get("QualificationTypeId") in MASTERS_IDS for q in params.get("QualificationRequirements") or []):
        fee += cents(reward * Decimal("0.05"))
    return reward + fee


def _page(items: list, req: dict) -> tuple[list, str | None]:
    size = req.get("MaxResults", 10)
    start = 0
    if req.get("NextToken"):
        try:
            start = int(json.loads(base64.urlsafe_b64decode(req["NextToken"].encode()))["offset"])
        except Exception:
            raise MTurkError(f"NextToken {req['NextToken'][:40]!r} is not valid") from None
    page = items[start:start + size]
    more = start + size < len(items)
    token = base64.urlsafe_b64encode(json.dumps({"offset": start + size}).encode()).decode() if more else None
    return page, token


class _Handler(BaseHTTPRequestHandler):
    server_version = "LocalMTurk/1.0"
    protocol_version = "HTTP/1.1"

    def setup(self) -> None:
        super().setup()  # answer in one segment: no Nagle / delayed-ACK stall per call
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, format: str, *args) -> None:  # no headers, no bodies
        log.debug("mturk-server %s", args[0] if args else "")

    def do_POST(self) -> None:  # noqa: N802 - the http.server name
        backend: MTurkBackend = self.server.backend  # type: ignore[attr-defined]
        try:
            length = int(self.headers.get("Content-Length") or 0)
            if length > MAX_BODY_BYTES:
                raise MTurkError(f"request body of {length} bytes is too large")
            raw = self.rfile.read(length) if length else b"{}"
            target = self.headers.get("X-Amz-Target", "")
            if not target.startswith(TARGET_PREFIX):
                raise MTurkError(f"X-Amz-Target {target[:80]!r} does not name an MTurk operation")
            if "Authorization" not in self.headers:
                raise MTurkError("request is not signed", turk_code="AWS.MissingAuthenticationToken")
            try:
                body = json.loads(raw or b"{}")
            except ValueError:
                raise MTurkError("request body is not JSON") from None
            result = backend.handle(target[len(TARGET_PREFIX):], body, self.server.model)  # type: ignore[attr-defined]
            self._send(200, result)
        except MTurkError as exc:
            self._send(exc.status, {"__type": exc.code, "Message": str(exc), "TurkErrorCode": exc.turk_code})
        except Exception as exc:  # a bug in the server: an MTurk-shaped fault, not a dropped socket
            log.exception("local MTurk server fault")
            self._send(500, {"__type": "ServiceFault", "Message": f"internal error: {type(exc).__name__}",
                             "TurkErrorCode": "AWS.MechanicalTurk.ServiceFault"})

    def _send(self, status: int, payload: dict) -> None:
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/x-amz-json-1.1")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("x-amzn-RequestId", str(uuid.uuid4()))
        self.end_headers()
        self.wfile.write(data)


class LocalMTurkServer(BackgroundHTTPServer):
    """The backend behind an HTTP server on 127.0.0.1 in a daemon thread."""

    handler = _Handler
    thread_name = "local-mturk"
    not_started = "the local MTurk server is not started; call start() first"

    def __init__(self, backend: MTurkBackend | None = None, host: str = "127.0.0.1", port: int = 0) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the local MTurk server listens on loopback only, got host {host!r}")
        super().__init__(host, port)
        self.backend = backend or MTurkBackend()

    def configure(self, httpd) -> None:
        httpd.backend = self.backend  # type: ignore[attr-defined]
        httpd.model = _service_model()  # type: ignore[attr-defined]


def mturk_client(endpoint: str, key_id: str = FAKE_KEY_ID, secret: str = FAKE_SECRET):
    """The unchanged boto3 ``mturk`` client, pointed at a local endpoint (fake credentials:
    the local server checks that a request is signed, not by whom)."""
    import boto3

    return boto3.client("mturk", endpoint_url=endpoint, region_name="us-east-1",
                        aws_access_key_id=key_id, aws_secret_access_key=secret)
