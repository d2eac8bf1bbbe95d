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
"""

from __future__ import annotations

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

from infra.background_http import BackgroundHTTPServer
from infra.label_images import store_pair_images
from infra.label_sources import HarvestReport
from infra.shards import RunStore, df_to_parquet_bytes, parquet_bytes_to_df

log = logging.getLogger(__name__)

PAGE_PATH = Path(__file__).with_name("templates") / "label_page.html"
_IMAGE_RE = re.compile(r"^/images/([0-9a-f]{40})\.png$")
_ANNOTATOR_RE = re.compile(r"[^A-Za-z0-9_.-]")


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


class LabelQueue:
    """Queued pairs, leases and answers of one run; thread-safe."""

    def __init__(self, run: RunStore, lease_s: float = 120.0, rng: np.random.Generator | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if lease_s <= 0:
            raise ValueError(f"lease_s must be > 0 seconds, got {lease_s}")
        self.run = run
        self.lease_s = lease_s
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.clock = clock
        self.lock = threading.Lock()
        self._requests: dict[str, pd.DataFrame] = {}
        self._pairs: dict[str, dict] = {}
        self._order: list[str] = []
        labels = run.read_labels()
        self._answered = set(labels.loc[labels["source"] == "web", "pair_id"].astype(str))
        self._leases: dict[str, _Lease] = {}

    def _reload(self) -> None:
        for key in self.run.store.list(f"{self.run.base}/web/queue/"):
            if key.endswith(".parquet") and key not in self._requests:
                frame = parquet_bytes_to_df(self.run.store.get_bytes(key))
                self._requests[key] = frame
                for row in frame.to_dict("records"):
                    if row["pair_id"] not in self._pairs:
                        self._pairs[row["pair_id"]] = row
                        self._order.append(row["pair_id"])

    def _leased(self) -> set[str]:
        now = self.clock()
        for lid in [lid for lid, lease in self._leases.items() if lease.expires <= now]:
            del self._leases[lid]
        return {lease.pair_id for lease in self._leases.values()}

    def waiting(self) -> int:
        with self.lock:
            self._reload()
            return sum(p not in self._answered for p in self._order)

    def next(self, annotator: str) -> dict | None:
        """Lease the next free pair to ``annotator``: image keys with the sides shuffled."""
        with self.lock:
            self._reload()
            busy = self._leased()
            for pid in self._order:
                if pid in self._answered or pid in busy:
                    continue
                left = "i" if self.rng.random() < 0.5 else "j"
                lease = _Lease(uuid.uuid4().hex, pid, annotator, left, self.clock() + self.lease_s)
                self._leases[lease.lease_id] = lease
                row = self._pairs[pid]
                right = "j" if left == "i" else "i"
                return {"lease_id": lease.lease_id, "goal_key": row["goal_key"], "left_key": row[f"{left}_key"],
                        "right_key": row[f"{right}_key"], "expires_in_s": self.lease_s}
            return None

    def answer(self, lease_id: str, answer: str, annotator: str) -> str:
        """Store an answer ("left", "right", "unknown") as a label. Returns "ok", or why not."""
        if answer not in ("left", "right", "unknown"):
            return "answer must be one of left, right, unknown"
        with self.lock:
            lease = self._leases.pop(lease_id, None)
            if lease is None:
                return "lease unknown or expired; fetch the next pair"
            if lease.pair_id in self._answered:
                return "this pair has been answered already"
            row = self._pairs[lease.pair_id]
            right = "j" if lease.left == "i" else "i"
            label = pd.DataFrame([{
                "label_id": f"web:{row['pair_id']}", "run_id": self.run.run_id, "request_id": row["request_id"],
                "pair_id": row["pair_id"], "s_i": list(row["s_i"]), "s_j": list(row["s_j"]),
                "goal": list(row["goal"]), "answer": {"left": lease.left, "right": right, "unknown": "unknown"}[answer],
                "source": "web", "annotator": annotator, "hit_id": "", "assignment_id": "",
                "created_at": pd.Timestamp.now(tz="UTC"),
            }])
            self.run.write_labels(f"web-{uuid.uuid4().hex}", label)
            self._answered.add(lease.pair_id)
            return "ok"


def clean_annotator(name: str | None) -> str:
    name = _ANNOTATOR_RE.sub("", name or "")[:64]
    return name or "anonymous"


class _Handler(BaseHTTPRequestHandler):
    server_version = "GEARLabels/1.0"

    def setup(self) -> None:
        super().setup()  # answer in one segment: no Nagle / delayed-ACK stall per call
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, format: str, *args) -> None:  # the URL carries the token: never log it
        log.debug("label-web %s", self.path.split("?", 1)[0])

    def _authorised(self) -> tuple[bool, dict]:
        query = parse_qs(urlparse(self.path).query)
        given = (query.get("token") or [""])[0]
        ok = bool(given) and hmac.compare_digest(given.encode(), self.server.token.encode())  # type: ignore[attr-defined]
        if not ok:
            self._send(403, b"forbidden: a valid ?token= is required\n", "text/plain; charset=utf-8")
        return ok, query

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode(), "application/json")

    def do_GET(self) -> None:  # noqa: N802
        ok, query = self._authorised()
        if not ok:
            return
        queue: LabelQueue = self.server.queue  # type: ignore[attr-defined]
        path = urlparse(self.path).path
        if path == "/":
            token_js = json.dumps(self.server.token).replace("<", "\\u003c")  # type: ignore[attr-defined]
            page = PAGE_PATH.read_text().replace("__TOKEN_JSON__", token_js)
            self._send(200, page.encode(), "text/html; charset=utf-8")
        elif path == "/api/next":
            item = queue.next(clean_annotator((query.get("annotator") or [""])[0]))
            waiting = queue.waiting()
            if item is None:
                self._json(200, {"lease_id": None, "waiting": waiting})
                return
            token = self.server.token  # type: ignore[attr-defined]
            url = lambda key: f"/images/{key.rsplit('/', 1)[1]}?token={token}"  # noqa: E731
            self._json(200, {"lease_id": item["lease_id"], "goal_url": url(item["goal_key"]),
                             "left_url": url(item["left_key"]), "right_url": url(item["right_key"]),
                             "waiting": waiting, "expires_in_s": item["expires_in_s"]})
        elif m := _IMAGE_RE.match(path):
            key = f"{queue.run.base}/images/{m.group(1)}.png"
            if not queue.run.store.exists(key):
                self._send(404, b"no such image\n", "text/plain; charset=utf-8")
                return
            self._send(200, queue.run.store.get_bytes(key), "image/png")
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def do_POST(self) -> None:  # noqa: N802
        ok, query = self._authorised()
        if not ok:
            return
        if urlparse(self.path).path != "/api/answer":
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        try:
            length = min(int(self.headers.get("Content-Length") or 0), 4096)
            body = json.loads(self.rfile.read(length) or b"{}")
            lease_id, answer = str(body.get("lease_id", "")), str(body.get("answer", ""))
            annotator = clean_annotator(str(body.get("annotator", "")) or (query.get("annotator") or [""])[0])
        except (ValueError, AttributeError):
            self._json(400, {"ok": False, "error": "body must be JSON with lease_id and answer"})
            return
        queue: LabelQueue = self.server.queue  # type: ignore[attr-defined]
        result = queue.answer(lease_id, answer, annotator)
        self._json(200 if result == "ok" else 409, {"ok": result == "ok", "error": None if result == "ok" else result,
                                                    "waiting": queue.waiting()})


class LabelWebServer(BackgroundHTTPServer):
    """The labelling app in a daemon thread; ``page_url`` is what to open in a browser."""

    handler = _Handler
    thread_name = "label-web"
    not_started = "the labelling page is not started; call start() first"

    def __init__(self, run_store: RunStore, token: str, host: str = "127.0.0.1", port: int = 0,
                 lease_s: float = 120.0, rng: np.random.Generator | None = None) -> None:
        if not isinstance(token, str) or len(token) < 8:
            raise ValueError("the labelling page needs a token of at least 8 characters "
                             "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(16))')")
        super().__init__(host, port)
        self.queue = LabelQueue(run_store, lease_s, rng)
        self.token = token

    @property
    def page_url(self) -> str:
        return f"{self.url}/?token={self.token}"

    def configure(self, httpd) -> None:
        httpd.token, httpd.queue = self.token, self.queue  # type: ignore[attr-defined]


def serve(run_store: RunStore, token: str, host: str = "127.0.0.1", port: int = 0, lease_s: float = 120.0,
          rng: np.random.Generator | None = None) -> LabelWebServer:
    """Start the labelling page for a run; returns the running server (stop() it, or use
    it as a context manager). Use port 0 for a free port; ``.page_url`` holds the link."""
    return LabelWebServer(run_store, token, host, port, lease_s, rng).start()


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
