"""A local labelling page: people answer comparisons in a browser.

``WebLabelSource.request`` renders each pair's images into the run's store and queues
the pairs (``runs/<run>/web/queue/<request_id>.parquet``). ``serve(run_store, token)``
starts a small web app (stdlib ``http.server``, threaded) that hands each annotator one
queued pair at a time: the goal image and two state images (sides shuffled), answered
with left / right / don't know by click or keyboard (ArrowLeft, ArrowRight, space).
Each answer is written as a label at once (``label_id = "web:<pair_id>"``, so a pair is
labelled once). Several annotators work at the same time: a pair handed out is leased
for ``lease_s`` seconds and not handed to anyone else meanwhile; an expired lease puts
the pair back in the queue.

Every route needs ``?token=<token>``; a missing or wrong token gets 403 and records
nothing. The page shows how many pairs are waiting.

Routes: ``GET /`` (the page), ``GET /api/next`` (lease the next pair), ``POST /api/answer``
(JSON ``{"lease_id", "answer"}``), ``GET /images/<hash>.png``.

Under load (bench/label_page_load.py: 200 concurrent leases and answers from one host)
every request is answered: the listen backlog takes the burst, a lease is O(log n) work
under the queue lock with no store IO, and answers arriving together are stored as one
label shard. A POST body must declare its Content-Length (a non-negative integer, at
most ``MAX_BODY_BYTES``: 413 above, 400 for garbage, 411 without) and arrive within
``read_timeout_s`` (408 otherwise); every read and write on a connection times out too.
Errors are JSON ``{"ok": false, "error": "..."}`` naming what is accepted; they repeat
no text of the request (a number at most, such as a refused Content-Length).
"""

from __future__ import annotations

import heapq
import hmac
import json
import logging
import re
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Callable
from urllib.parse import parse_qs, urlparse

import numpy as np
import pandas as pd

from infra.background_http import BackgroundHTTPServer, PooledHTTPServer
from infra.label_images import store_pair_images
from infra.label_sources import HarvestReport
from infra.shards import RunStore, df_to_parquet_bytes, parquet_bytes_to_df

log = logging.getLogger(__name__)

PAGE_PATH = Path(__file__).with_name("templates") / "label_page.html"
_IMAGE_RE = re.compile(r"^/images/([0-9a-f]{40})\.png$")
_ANNOTATOR_RE = re.compile(r"[^A-Za-z0-9_.-]")
_LENGTH_RE = re.compile(r"[0-9]+")
_SIGNED_INT_RE = re.compile(r"[-+]?[0-9]{1,18}")
MAX_BODY_BYTES = 64 * 1024  # an answer is ~100 bytes; 64 KiB leaves room, and bounds what one request costs


class WebLabelSource:
    """The LabelSource for the local page: ``request`` queues, ``harvest`` counts arrivals."""

    name = "web"

    def __init__(self, env=None, image_size: int = 128) -> None:
        self.env = env  # renders the images; harvest alone needs no env
        self.image_size = image_size

    def request(self, run: RunStore, request_id: str, pairs: pd.DataFrame) -> None:
        if pairs.empty:
            return
        if self.env is None:
            raise ValueError("WebLabelSource needs the env to render the pair images: build it as "
                             "WebLabelSource(env) (e.g. WebLabelSource(ctx.make_env()))")
        keys = store_pair_images(run.store, run.run_id, self.env,
                                 [(r.goal, r.s_i, r.s_j) for r in pairs.itertuples(index=False)], self.image_size)
        queued = pd.DataFrame({
            "pair_id": pairs["pair_id"].astype(str).to_numpy(), "request_id": request_id,
            "s_i": pairs["s_i"].map(lambda v: [float(x) for x in v]).to_list(),
            "s_j": pairs["s_j"].map(lambda v: [float(x) for x in v]).to_list(),
            "goal": pairs["goal"].map(lambda v: [float(x) for x in v]).to_list(),
            "goal_key": [k.goal for k in keys], "i_key": [k.s_i for k in keys], "j_key": [k.s_j for k in keys],
        })
        run.store.put_bytes(f"{run.base}/web/queue/{request_id}.parquet", df_to_parquet_bytes(queued))

    def harvest(self, run: RunStore) -> HarvestReport:
        """Web labels are stored the moment they are given; this reports the new ones."""
        labels = run.read_labels()
        web = labels[labels["source"] == "web"]
        cursor_key = f"{run.base}/web/harvested.json"
        seen = set(json.loads(run.store.get_bytes(cursor_key))) if run.store.exists(cursor_key) else set()
        fresh = web[~web["label_id"].isin(seen)]
        if len(fresh):
            run.store.put_bytes(cursor_key, json.dumps(sorted(seen | set(fresh["label_id"]))).encode())
        return HarvestReport(source=self.name, new_labels=len(fresh), annotators=set(fresh["annotator"]))


@dataclass
class _Lease:
    lease_id: str
    pair_id: str
    annotator: str
    left: str  # "i" or "j": which state is shown on the left
    expires: float


class LabelStoreError(RuntimeError):
    """An answer's label could not be written to the store (the answer may be sent again)."""


@dataclass
class _PendingLabel:
    row: dict
    done: bool = False
    error: BaseException | None = None


class LabelQueue:
    """Queued pairs, leases and answers of one run; thread-safe.

    ``lock`` guards the in-memory state only and is held for O(log n) work per call: no
    store IO happens under it. Free pairs sit in a heap by queue position and leases in a
    heap by expiry, so a lease costs O(log n) however many pairs are queued or answered.
    Queue files (immutable once written) are read once each; the queue folder is listed
    again at most every ``refresh_s`` seconds, by one thread while the others go on with
    what is known. Answers given at the same time are written together, one label shard
    per batch (group commit, the writer waiting ``commit_delay_s`` for more to join): an
    answer returns "ok" only once its label is stored.
    """

    def __init__(self, run: RunStore, lease_s: float = 120.0, rng: np.random.Generator | None = None,
                 clock: Callable[[], float] = time.monotonic, refresh_s: float = 1.0,
                 commit_delay_s: float = 0.02) -> None:
        if lease_s <= 0:
            raise ValueError(f"lease_s must be > 0 seconds, got {lease_s}")
        if refresh_s < 0 or commit_delay_s < 0:
            raise ValueError(f"refresh_s and commit_delay_s must be >= 0 seconds, got {refresh_s}, {commit_delay_s}")
        self.run = run
        self.lease_s = lease_s
        self.refresh_s = refresh_s
        self.commit_delay_s = commit_delay_s
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.clock = clock
        self.lock = threading.Lock()
        self._refresh_lock = threading.Lock()  # one thread lists / reads new queue files at a time
        self._last_refresh = -float("inf")  # time.monotonic() of the last listing
        self._queue_keys: set[str] = set()  # queue files read (immutable: read once)
        self._pairs: dict[str, dict] = {}
        self._order: list[str] = []
        self._position: dict[str, int] = {}  # pair id -> its index in _order
        self._free: list[tuple[int, str]] = []  # heap (position, pair id): neither answered nor leased
        self._expiry: list[tuple[float, str]] = []  # heap (expires, lease id), pruned lazily
        self._leases: dict[str, _Lease] = {}
        labels = run.read_labels()
        self._answered = set(labels.loc[labels["source"] == "web", "pair_id"].astype(str))  # stored or being stored
        self._waiting = 0  # queued pairs not answered (leased ones included)
        self._commit_cond = threading.Condition()
        self._pending: list[_PendingLabel] = []
        self._committing = False
        self._refresh(force=True)

    # ---- the queue folder -------------------------------------------------------------
    def _refresh(self, force: bool = False) -> None:
        if not force and time.monotonic() - self._last_refresh < self.refresh_s:
            return
        if not self._refresh_lock.acquire(blocking=force):
            return  # another thread is listing: go on with the pairs known
        try:
            if not force and time.monotonic() - self._last_refresh < self.refresh_s:
                return
            prefix = f"{self.run.base}/web/queue/"  # store IO below: outside self.lock
            try:
                keys = [k for k in self.run.store.list(prefix) if k.endswith(".parquet") and k not in self._queue_keys]
            except Exception:
                if force:
                    raise
                log.warning("label-web: listing %s failed; serving the pairs known so far", prefix, exc_info=True)
                keys = []
            frames = []
            for key in keys:
                try:
                    frames.append(parquet_bytes_to_df(self.run.store.get_bytes(key)))
                except Exception:
                    if force:
                        raise
                    log.warning("label-web: queue file %s cannot be read; its pairs are left out", key, exc_info=True)
                self._queue_keys.add(key)  # read once, or given up on once (queue files are immutable)
            with self.lock:
                for frame in frames:
                    for row in frame.to_dict("records"):
                        self._add_pair(row)
            self._last_refresh = time.monotonic()
        finally:
            self._refresh_lock.release()

    def _add_pair(self, row: dict) -> None:  # under self.lock
        pid = str(row["pair_id"])
        if pid in self._pairs:
            return
        self._pairs[pid] = row
        self._position[pid] = len(self._order)
        self._order.append(pid)
        if pid not in self._answered:
            heapq.heappush(self._free, (self._position[pid], pid))
            self._waiting += 1

    def _expire(self, now: float) -> None:  # under self.lock: expired leases put their pair back
        while self._expiry and self._expiry[0][0] <= now:
            _, lid = heapq.heappop(self._expiry)
            lease = self._leases.pop(lid, None)
            if lease is not None and lease.pair_id not in self._answered:
                heapq.heappush(self._free, (self._position[lease.pair_id], lease.pair_id))

    # ---- leases and answers -------------------------------------------------------------
    def waiting(self) -> int:
        self._refresh()
        with self.lock:
            return self._waiting

    def next(self, annotator: str) -> dict | None:
        """Lease the next free pair to ``annotator``: image keys with the sides shuffled
        (and ``waiting``, the pairs not answered yet)."""
        self._refresh()
        with self.lock:
            now = self.clock()
            self._expire(now)
            while self._free:
                _, pid = heapq.heappop(self._free)
                if pid in self._answered:
                    continue
                left = "i" if self.rng.random() < 0.5 else "j"
                lease = _Lease(uuid.uuid4().hex, pid, annotator, left, now + self.lease_s)
                self._leases[lease.lease_id] = lease
                heapq.heappush(self._expiry, (lease.expires, lease.lease_id))
                row = self._pairs[pid]
                right = "j" if left == "i" else "i"
                return {"lease_id": lease.lease_id, "goal_key": row["goal_key"], "left_key": row[f"{left}_key"],
                        "right_key": row[f"{right}_key"], "expires_in_s": self.lease_s, "waiting": self._waiting}
            return None

    def answer(self, lease_id: str, answer: str, annotator: str) -> str:
        """Store an answer ("left", "right", "unknown") as a label. Returns "ok" once the
        label is stored, or why not; raises LabelStoreError if the store fails (the lease
        then holds again: the same answer may be sent again)."""
        if answer not in ("left", "right", "unknown"):
            return "answer must be one of left, right, unknown"
        with self.lock:
            lease = self._leases.pop(lease_id, None)
            if lease is None:
                return "lease unknown or expired; fetch the next pair"
            if lease.pair_id in self._answered:
                return "this pair has been answered already"
            self._answered.add(lease.pair_id)  # claimed: no second answer, lease or write for it
            self._waiting -= 1
            row = self._pairs[lease.pair_id]
        right = "j" if lease.left == "i" else "i"
        label = {
            "label_id": f"web:{row['pair_id']}", "run_id": self.run.run_id, "request_id": row["request_id"],
            "pair_id": row["pair_id"], "s_i": list(row["s_i"]), "s_j": list(row["s_j"]),
            "goal": list(row["goal"]), "answer": {"left": lease.left, "right": right, "unknown": "unknown"}[answer],
            "source": "web", "annotator": annotator, "hit_id": "", "assignment_id": "",
            "created_at": pd.Timestamp.now(tz="UTC"),
        }
        try:
            self._commit(label)
        except BaseException:
            with self.lock:  # not stored: the pair is open again and this lease may retry
                self._answered.discard(lease.pair_id)
                self._waiting += 1
                self._leases[lease.lease_id] = lease
                heapq.heappush(self._expiry, (lease.expires, lease.lease_id))  # its entry may be gone
            raise
        return "ok"

    def _commit(self, row: dict) -> None:
        """Store ``row`` as a label; returns once it is stored. Threads answering meanwhile
        queue their rows; whoever finds no write in progress writes all queued rows as one
        shard (outside ``self.lock``), the others wait for that write."""
        item = _PendingLabel(row)
        with self._commit_cond:
            self._pending.append(item)
            while not item.done:
                if self._committing:
                    self._commit_cond.wait()
                    continue
                self._committing = True
                if self.commit_delay_s > 0:  # answers given at about the same time join this shard
                    self._commit_cond.release()
                    time.sleep(self.commit_delay_s)
                    self._commit_cond.acquire()
                batch, self._pending = self._pending, []
                self._commit_cond.release()
                error: BaseException | None = None
                try:
                    self.run.write_labels(f"web-{uuid.uuid4().hex}", pd.DataFrame([it.row for it in batch]))
                except BaseException as exc:  # every waiter of this batch learns it failed
                    error = exc
                finally:
                    self._commit_cond.acquire()
                for it in batch:
                    it.done, it.error = True, error
                self._committing = False
                self._commit_cond.notify_all()
        if item.error is not None:
            raise LabelStoreError(f"the label could not be stored: {item.error}") from item.error


def clean_annotator(name: str | None) -> str:
    name = _ANNOTATOR_RE.sub("", name or "")[:64]
    return name or "anonymous"


class _BodyError(Exception):
    """A request body refused before it is parsed: the status and the message to send."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class _Handler(BaseHTTPRequestHandler):
    server_version = "GEARLabels/1.0"
    disable_nagle_algorithm = True  # answer in one segment: no Nagle / delayed-ACK stall per call

    def setup(self) -> None:
        # every read and write on the connection times out: a client that stops sending
        # (a short body, a stalled header) cannot hold a thread forever
        self.timeout = self.server.read_timeout_s  # type: ignore[attr-defined]
        self._responded = False
        self._body_read = True  # False while a POST body may sit unread in the socket
        super().setup()

    def log_message(self, format: str, *args) -> None:  # the URL carries the token: never log it
        log.debug("label-web %s", getattr(self, "path", "").split("?", 1)[0])

    def _authorised(self) -> tuple[bool, dict]:
        query = parse_qs(urlparse(self.path).query)
        given = (query.get("token") or [""])[0]
        ok = bool(given) and hmac.compare_digest(given.encode(), self.server.token.encode())  # type: ignore[attr-defined]
        if not ok:
            self._send(403, b"forbidden: a valid ?token= is required\n", "text/plain; charset=utf-8")
        return ok, query

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self._responded = True
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if status >= 400 and not self._body_read:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode(), "application/json")

    def _guarded(self, route: Callable[[], None]) -> None:
        """Run a route; an unexpected error answers 500 (logged) instead of a dropped
        connection, and a refused POST body is drained before the socket closes."""
        try:
            route()
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True  # the client went away
        except Exception:
            log.exception("label-web: %s %s failed", self.command, self.path.split("?", 1)[0])
            if not self._responded:
                try:
                    self._json(500, {"ok": False, "error": "internal error (see the server log); try again"})
                except OSError:
                    pass
            self.close_connection = True
        if not self._body_read:
            self._linger()

    def _linger(self) -> None:
        """Close gracefully with a body left unread: send FIN, then read (and drop) what the
        client still sends for a moment. Closing with unread bytes would send a reset that
        can destroy the response before the client reads it."""
        self.close_connection = True
        try:
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + min(1.0, self.server.read_timeout_s)  # type: ignore[attr-defined]
            drained = 0
            while drained < 4 * MAX_BODY_BYTES and (left := deadline - time.monotonic()) > 0:
                self.connection.settimeout(left)
                data = self.connection.recv(65536)
                if not data:
                    break
                drained += len(data)
        except OSError:
            pass

    def do_GET(self) -> None:  # noqa: N802
        self._guarded(self._get)

    def do_POST(self) -> None:  # noqa: N802
        self._body_read = False
        self._guarded(self._post)

    def _get(self) -> None:
        ok, query = self._authorised()
        if not ok:
            return
        queue: LabelQueue = self.server.queue  # type: ignore[attr-defined]
        path = urlparse(self.path).path
        if path == "/":
            self._send(200, self.server.page, "text/html; charset=utf-8")  # type: ignore[attr-defined]
        elif path == "/api/next":
            item = queue.next(clean_annotator((query.get("annotator") or [""])[0]))
            if item is None:
                self._json(200, {"lease_id": None, "waiting": queue.waiting()})
                return
            token = self.server.token  # type: ignore[attr-defined]
            url = lambda key: f"/images/{key.rsplit('/', 1)[1]}?token={token}"  # noqa: E731
            self._json(200, {"lease_id": item["lease_id"], "goal_url": url(item["goal_key"]),
                             "left_url": url(item["left_key"]), "right_url": url(item["right_key"]),
                             "waiting": item["waiting"], "expires_in_s": item["expires_in_s"]})
        elif m := _IMAGE_RE.match(path):
            key = f"{queue.run.base}/images/{m.group(1)}.png"
            if not queue.run.store.exists(key):
                self._send(404, b"no such image\n", "text/plain; charset=utf-8")
                return
            self._send(200, queue.run.store.get_bytes(key), "image/png")
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def _content_length(self) -> int:
        """The body's declared length, checked: present, one value, a non-negative integer,
        within ``max_body_bytes``; raises _BodyError otherwise."""
        limit = self.server.max_body_bytes  # type: ignore[attr-defined]
        accepted = f"a JSON body of at most {limit} bytes with its Content-Length"
        if self.headers.get("Transfer-Encoding"):
            raise _BodyError(411, f"Transfer-Encoding is not accepted; send {accepted}")
        values = {v.strip() for v in self.headers.get_all("Content-Length") or []}
        if not values:
            raise _BodyError(411, f"Content-Length is required; send {accepted}")
        if len(values) > 1:
            raise _BodyError(400, f"conflicting Content-Length headers; send one: {accepted}")
        raw = values.pop()
        if not _LENGTH_RE.fullmatch(raw):
            shown = f" {raw}" if _SIGNED_INT_RE.fullmatch(raw) else ""  # only digits are echoed
            raise _BodyError(400, f"Content-Length{shown} is not a non-negative integer; send {accepted}")
        if len(raw) > 18 or int(raw) > limit:
            shown = raw if len(raw) <= 18 else f"{raw[:18]}... ({len(raw)} digits)"
            raise _BodyError(413, f"body of {shown} bytes is over the limit of {limit} bytes "
                                  f"({limit // 1024} KiB); send {accepted}")
        return int(raw)

    def _read_body(self, length: int) -> bytes:
        """Exactly ``length`` bytes, all within ``read_timeout_s`` (a total deadline, not
        per read: a client trickling bytes is cut off too); raises _BodyError otherwise."""
        timeout_s = self.server.read_timeout_s  # type: ignore[attr-defined]
        deadline = time.monotonic() + timeout_s
        chunks, got = [], 0
        try:
            while got < length:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                self.connection.settimeout(left)
                chunk = self.rfile.read1(length - got)
                if not chunk:
                    raise _BodyError(400, f"the body ended after {got} of the {length} bytes its Content-Length "
                                          "declared; send the whole body")
                chunks.append(chunk)
                got += len(chunk)
        except TimeoutError:
            raise _BodyError(408, f"the body did not arrive within {timeout_s:g} s: got {got} of the {length} bytes "
                                  "its Content-Length declared; send the whole body at once") from None
        finally:
            self.connection.settimeout(timeout_s)
        self._body_read = True
        return b"".join(chunks)

    def _post(self) -> None:
        ok, query = self._authorised()
        if not ok:
            return
        if urlparse(self.path).path != "/api/answer":
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        shape = 'a JSON object {"lease_id": "<from /api/next>", "answer": "left" | "right" | "unknown"}'
        try:
            raw = self._read_body(self._content_length())
        except _BodyError as exc:
            self._json(exc.status, {"ok": False, "error": str(exc)})
            return
        try:
            body = json.loads(raw)
        except (ValueError, RecursionError):  # RecursionError: nesting too deep for the parser
            self._json(400, {"ok": False,
                             "error": f"the body is not valid JSON (or is nested too deeply); send {shape}"})
            return
        if not isinstance(body, dict):
            self._json(400, {"ok": False, "error": f"the body must be {shape}"})
            return
        lease_id, answer, annotator = body.get("lease_id"), body.get("answer"), body.get("annotator", "")
        if not isinstance(lease_id, str) or not isinstance(answer, str) or not isinstance(annotator, (str, type(None))):
            self._json(400, {"ok": False,
                             "error": f"lease_id, answer (and annotator, if given) must be strings: send {shape}"})
            return
        if answer not in ("left", "right", "unknown"):
            self._json(400, {"ok": False, "error": f"answer must be one of left, right, unknown: send {shape}"})
            return
        annotator = clean_annotator(annotator or (query.get("annotator") or [""])[0])
        queue: LabelQueue = self.server.queue  # type: ignore[attr-defined]
        try:
            result = queue.answer(lease_id, answer, annotator)
        except LabelStoreError:
            log.exception("label-web: an answer could not be stored")
            self._json(503, {"ok": False, "error": "the answer could not be stored (see the server log); "
                                                   "send it again with the same lease_id"})
            return
        self._json(200 if result == "ok" else 409, {"ok": result == "ok", "error": None if result == "ok" else result,
                                                    "waiting": queue.waiting()})


class LabelWebServer(BackgroundHTTPServer):
    """The labelling app in a daemon thread; ``page_url`` is what to open in a browser.

    ``read_timeout_s`` bounds every read and write on a connection and the whole body of
    a POST (a stalled client gets 408 or is closed); bodies over ``max_body_bytes`` get
    413. The listen backlog (``request_queue_size``) takes bursts of connections.
    """

    handler = _Handler
    server_class = PooledHTTPServer
    thread_name = "label-web"
    not_started = "the labelling page is not started; call start() first"

    def __init__(self, run_store: RunStore, token: str, host: str = "127.0.0.1", port: int = 0,
                 lease_s: float = 120.0, rng: np.random.Generator | None = None, read_timeout_s: float = 10.0,
                 max_body_bytes: int = MAX_BODY_BYTES) -> None:
        if not isinstance(token, str) or len(token) < 8:
            raise ValueError("the labelling page needs a token of at least 8 characters "
                             "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(16))')")
        if not read_timeout_s > 0:
            raise ValueError(f"read_timeout_s must be > 0 seconds, got {read_timeout_s}")
        if not 0 < max_body_bytes <= MAX_BODY_BYTES:
            raise ValueError(f"max_body_bytes must be 1 to {MAX_BODY_BYTES}, got {max_body_bytes}")
        super().__init__(host, port)
        self.queue = LabelQueue(run_store, lease_s, rng)
        self.token = token
        self.read_timeout_s = read_timeout_s
        self.max_body_bytes = max_body_bytes

    @property
    def page_url(self) -> str:
        return f"{self.url}/?token={self.token}"

    def configure(self, httpd) -> None:
        token_js = json.dumps(self.token).replace("<", "\\u003c")
        httpd.token, httpd.queue = self.token, self.queue  # type: ignore[attr-defined]
        httpd.read_timeout_s = self.read_timeout_s  # type: ignore[attr-defined]
        httpd.max_body_bytes = self.max_body_bytes  # type: ignore[attr-defined]
        httpd.page = PAGE_PATH.read_text().replace("__TOKEN_JSON__", token_js).encode()  # type: ignore[attr-defined]


def serve(run_store: RunStore, token: str, host: str = "127.0.0.1", port: int = 0, lease_s: float = 120.0,
          rng: np.random.Generator | None = None, read_timeout_s: float = 10.0) -> LabelWebServer:
    """Start the labelling page for a run; returns the running server (stop() it, or use
    it as a context manager). Use port 0 for a free port; ``.page_url`` holds the link."""
    return LabelWebServer(run_store, token, host, port, lease_s, rng, read_timeout_s).start()


def serve_forever(data_dir: str, run_id: str, host: str = "127.0.0.1", port: int = 8765, token: str | None = None,
                  endpoint_url: str | None = None) -> int:
    """``gear label serve``: serve a run's queue until Ctrl-C; prints the page's link.
    Without a token a random one is made (and printed: it is the only way in)."""
    import secrets

    from infra.blob_store import open_store

    store = open_store(data_dir, endpoint_url=endpoint_url)
    run = RunStore(store, run_id)
    if run.read_state() is None:
        raise ValueError(f"no run {run_id!r} under {store.url}; runs there: "
                         f"{', '.join(sorted({k.split('/')[1] for k in store.list('runs/')})) or 'none'}")
    token = token or secrets.token_urlsafe(16)
    app = serve(run, token, host, port)
    print(f"labelling page for run {run_id}: {app.page_url}  ({app.queue.waiting()} pairs waiting; Ctrl-C stops)",
          flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
