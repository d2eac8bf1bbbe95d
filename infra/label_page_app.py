"""The local labelling page as a FastAPI app: its routes, its token, and the checks on an answer.

Routes: ``GET /`` (the page), ``GET /api/next`` (lease the next pair), ``POST /api/answer``
(JSON ``{"lease_id", "answer"}``), ``GET /images/<hash>.png``. Every route needs
``?token=<token>``; a missing or wrong token gets 403 and records nothing. Other paths
get 404 (after the token check).

An answer's body must declare its Content-Length (a non-negative integer, at most
``max_body_bytes``: 413 above, 400 for garbage or conflicting values, 411 without it or
with a Transfer-Encoding) and arrive within ``read_timeout_s`` (408 otherwise); it is
validated by a pydantic model (400 naming the accepted shape). Errors are JSON
``{"ok": false, "error": "..."}`` naming what is accepted; they repeat no text of the
request (a number at most, such as a refused Content-Length). Every response closes
its connection (``Connection: close``), as HTTP/1.0 did, and is never cached.

The event loop never touches the store: a lease is O(log n) work under the queue's
lock, done in the loop (the queue folder is listed again, when due, in a worker
thread); an answer claims its lease in the loop and waits for its group commit
(``GroupCommit``: answers given together are written as one label shard by one worker
thread); images are read in worker threads.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import re
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Literal

from fastapi import Depends, FastAPI, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from infra.label_queue import Claim, LabelQueue, LabelStoreError

log = logging.getLogger(__name__)

PAGE_PATH = Path(__file__).with_name("templates") / "label_page.html"
MAX_BODY_BYTES = 64 * 1024  # an answer is ~100 bytes; 64 KiB leaves room, and bounds what one request costs
ANSWER_SHAPE = 'a JSON object {"lease_id": "<from /api/next>", "answer": "left" | "right" | "unknown"}'
HEADERS = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff", "Connection": "close"}
_IMAGE_NAME_RE = re.compile(r"[0-9a-f]{40}\.png")
_ANNOTATOR_RE = re.compile(r"[^A-Za-z0-9_.-]")
_LENGTH_RE = re.compile(r"[0-9]+")
_SIGNED_INT_RE = re.compile(r"[-+]?[0-9]{1,18}")


class Refused(Exception):
    """A request answered with an error: the status and the message (JSON, or plain text)."""

    def __init__(self, status: int, message: str, as_json: bool = True) -> None:
        super().__init__(message)
        self.status = status
        self.as_json = as_json


def respond(status: int, body: bytes, media_type: str) -> Response:
    return Response(body, status_code=status, media_type=media_type, headers=HEADERS)


def respond_json(status: int, payload: dict) -> Response:
    return respond(status, json.dumps(payload).encode(), "application/json")


def refusal_body(message: str) -> bytes:
    return json.dumps({"ok": False, "error": message}).encode()


def clean_annotator(name: str | None) -> str:
    name = _ANNOTATOR_RE.sub("", name or "")[:64]
    return name or "anonymous"


def declared_body_length(lengths: list[str], transfer_encoding: bool, limit: int) -> int:
    """The body's declared length, checked: present, one value, a non-negative integer,
    within ``limit``; raises Refused (411, 400 or 413) otherwise. ``lengths`` are the raw
    values of every Content-Length header."""
    accepted = f"a JSON body of at most {limit} bytes with its Content-Length"
    if transfer_encoding:
        raise Refused(411, f"Transfer-Encoding is not accepted; send {accepted}")
    values = {v.strip() for v in lengths}
    if not values:
        raise Refused(411, f"Content-Length is required; send {accepted}")
    if len(values) > 1:
        raise Refused(400, f"conflicting Content-Length headers; send one: {accepted}")
    raw = values.pop()
    if not _LENGTH_RE.fullmatch(raw):
        shown = f" {raw}" if _SIGNED_INT_RE.fullmatch(raw) else ""  # only digits are echoed
        raise Refused(400, f"Content-Length{shown} is not a non-negative integer; send {accepted}")
    if len(raw) > 18 or int(raw) > limit:
        shown = raw if len(raw) <= 18 else f"{raw[:18]}... ({len(raw)} digits)"
        raise Refused(413, f"body of {shown} bytes is over the limit of {limit} bytes "
                           f"({limit // 1024} KiB); send {accepted}")
    return int(raw)


async def read_body(request: Request, length: int, timeout_s: float) -> bytes:
    """Exactly ``length`` bytes, all within ``timeout_s`` (a total deadline, not per read:
    a client trickling bytes is cut off too); raises Refused (408, 400) otherwise."""
    chunks: list[bytes] = []
    got = 0
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                chunks.append(chunk)
                got += len(chunk)
    except TimeoutError:
        raise Refused(408, f"the body did not arrive within {timeout_s:g} s: got {got} of the {length} bytes "
                           "its Content-Length declared; send the whole body at once") from None
    except ClientDisconnect:
        pass  # reported below (if the client still listens)
    if got < length:
        raise Refused(400, f"the body ended after {got} of the {length} bytes its Content-Length declared; "
                           "send the whole body")
    return b"".join(chunks)


class AnswerBody(BaseModel):
    """``POST /api/answer``'s body; other members (a comment, say) are ignored."""

    model_config = ConfigDict(strict=True)

    lease_id: str
    answer: Literal["left", "right", "unknown"]
    annotator: str | None = None


def parse_answer_body(raw: bytes) -> AnswerBody:
    """The body as an AnswerBody; raises Refused(400) naming the accepted shape."""
    try:
        return AnswerBody.model_validate_json(raw)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_context=False)
    kinds = {e["type"] for e in errors}
    if "json_invalid" in kinds:
        raise Refused(400, f"the body is not valid JSON (or is nested too deeply); send {ANSWER_SHAPE}")
    if "model_type" in kinds:
        raise Refused(400, f"the body must be {ANSWER_SHAPE}")
    if all(e["type"] == "literal_error" and isinstance(e.get("input"), str) for e in errors):
        raise Refused(400, f"answer must be one of left, right, unknown: send {ANSWER_SHAPE}")
    raise Refused(400, f"lease_id, answer (and annotator, if given) must be strings: send {ANSWER_SHAPE}")


class GroupCommit:
    """Answers stored together: claimed labels given within ``delay_s`` of each other
    are written as one label shard, by one worker thread, while the event loop goes on.
    ``store(claim)`` returns once its label is stored, or raises LabelStoreError (the
    claim is then released: the same lease may answer again). One per event loop."""

    def __init__(self, queue: LabelQueue, delay_s: float) -> None:
        self.queue = queue
        self.delay_s = delay_s
        self._pending: list[tuple[Claim, asyncio.Future]] = []
        self._writer: asyncio.Task | None = None

    async def store(self, claim: Claim) -> None:
        done = asyncio.get_running_loop().create_future()
        self._pending.append((claim, done))
        if self._writer is None:
            self._writer = asyncio.create_task(self._write())
        await done

    async def _write(self) -> None:
        try:
            while self._pending:
                if self.delay_s > 0:  # answers given at about the same time join this shard
                    await asyncio.sleep(self.delay_s)
                batch, self._pending = self._pending, []
                try:
                    await run_in_threadpool(self.queue.store_labels, [claim.label for claim, _ in batch])
                except BaseException as exc:  # every answer of this batch learns it failed
                    for claim, done in batch:
                        self.queue.release(claim)
                        if not done.done():
                            done.set_exception(LabelStoreError(f"the label could not be stored: {exc}"))
                    if not isinstance(exc, Exception):
                        raise  # cancelled: the server is stopping
                else:
                    for _, done in batch:
                        if not done.done():  # a request cancelled meanwhile: its label is stored all the same
                            done.set_result(None)
        finally:
            self._writer = None


def _first(request: Request, name: str) -> str:
    values = request.query_params.getlist(name)
    return values[0] if values else ""


def build_label_app(queue: LabelQueue, token: str, read_timeout_s: float = 10.0,
                    max_body_bytes: int = MAX_BODY_BYTES) -> FastAPI:
    """The app serving ``queue``; ``token`` guards every route."""
    token_js = json.dumps(token).replace("<", "\\u003c")
    page = PAGE_PATH.read_text().replace("__TOKEN_JSON__", token_js).encode()
    expected = token.encode()

    async def require_token(request: Request) -> None:
        given = _first(request, "token")
        if not (given and hmac.compare_digest(given.encode(), expected)):
            raise Refused(403, "forbidden: a valid ?token= is required\n", as_json=False)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        yield {"group_commit": GroupCommit(queue, queue.commit_delay_s)}  # request.state: one per event loop

    app = FastAPI(title="GEAR labels", dependencies=[Depends(require_token)], lifespan=lifespan,
                  openapi_url=None, docs_url=None, redoc_url=None)

    @app.exception_handler(Refused)
    async def refused(_request: Request, exc: Refused) -> Response:
        if exc.as_json:
            return respond(exc.status, refusal_body(str(exc)), "application/json")
        return respond(exc.status, str(exc).encode(), "text/plain; charset=utf-8")

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> Response:
        log.error("label-web: %s %s failed", request.method, request.url.path, exc_info=exc)
        return respond_json(500, {"ok": False, "error": "internal error (see the server log); try again"})

    @app.get("/")
    async def label_page() -> Response:
        return respond(200, page, "text/html; charset=utf-8")

    @app.get("/api/next")
    async def next_pair(request: Request) -> Response:
        if queue.refresh_due():  # store IO: in a worker thread
            await run_in_threadpool(queue.refresh)
        item = queue.next(clean_annotator(_first(request, "annotator")), refresh=False)  # O(log n), no IO
        if item is None:
            return respond_json(200, {"lease_id": None, "waiting": queue.waiting(refresh=False)})
        url = lambda key: f"/images/{key.rsplit('/', 1)[1]}?token={token}"  # noqa: E731
        return respond_json(200, {"lease_id": item["lease_id"], "goal_url": url(item["goal_key"]),
                                  "left_url": url(item["left_key"]), "right_url": url(item["right_key"]),
                                  "waiting": item["waiting"], "expires_in_s": item["expires_in_s"]})

    @app.get("/images/{name}")
    def image(name: str) -> Response:  # a plain def: FastAPI runs it in a worker thread (store IO)
        if not _IMAGE_NAME_RE.fullmatch(name):
            raise Refused(404, "not found\n", as_json=False)
        key = f"{queue.run.base}/images/{name}"
        if not queue.run.store.exists(key):
            raise Refused(404, "no such image\n", as_json=False)
        return respond(200, queue.run.store.get_bytes(key), "image/png")

    @app.post("/api/answer")
    async def answer(request: Request) -> Response:
        length = declared_body_length(request.headers.getlist("content-length"),
                                      "transfer-encoding" in request.headers, max_body_bytes)
        body = parse_answer_body(await read_body(request, length, read_timeout_s))
        annotator = clean_annotator(body.annotator or _first(request, "annotator"))

        claim = queue.claim(body.lease_id, body.answer, annotator)  # O(1) under the queue lock, no IO
        if isinstance(claim, str):
            return respond_json(409, {"ok": False, "error": claim, "waiting": queue.waiting(refresh=False)})
        try:
            await request.state.group_commit.store(claim)
        except LabelStoreError:
            log.exception("label-web: an answer could not be stored")
            return respond_json(503, {"ok": False, "error": "the answer could not be stored (see the server log); "
                                                            "send it again with the same lease_id"})
        return respond_json(200, {"ok": True, "error": None, "waiting": queue.waiting(refresh=False)})

    @app.api_route("/{path:path}", methods=["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"])
    async def not_found(path: str) -> Response:
        raise Refused(404, "not found\n", as_json=False)

    return app
