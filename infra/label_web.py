"""A local labelling page: people answer comparisons in a browser.

``WebLabelSource.request`` renders each pair's images into the run's store and queues
the pairs (``runs/<run>/web/queue/<request_id>.parquet``). ``serve(run_store, token)``
starts the page (a FastAPI app, infra.label_page_app, served by uvicorn in a background
thread; ``serve_forever`` serves it in the foreground) that hands each annotator one
queued pair at a time: the goal image and two state images (sides shuffled), answered
with left / right / don't know by click or keyboard (ArrowLeft, ArrowRight, space).
Each answer is written as a label at once (``label_id = "web:<pair_id>"``, so a pair is
labelled once). Several annotators work at the same time: a pair handed out is leased
for ``lease_s`` seconds and not handed to anyone else meanwhile; an expired lease puts
the pair back in the queue (infra.label_queue).

Every route needs ``?token=<token>``; a missing or wrong token gets 403 and records
nothing. The page shows how many pairs are waiting.

Routes: ``GET /`` (the page), ``GET /api/next`` (lease the next pair), ``POST /api/answer``
(JSON ``{"lease_id", "answer"}``), ``GET /images/<hash>.png``.

Under load (bench/label_page_load.py: 200 concurrent leases and answers from one host)
every request is answered: the listen backlog (``BACKLOG``) takes the burst, a lease is
O(log n) work under the queue lock with no store IO, and answers arriving together are
stored as one label shard. A POST body must declare its Content-Length (a non-negative
integer, at most ``MAX_BODY_BYTES``: 413 above, 400 for garbage, 411 without) and arrive
within ``read_timeout_s`` (408 otherwise); a request head must arrive within it too
(infra.label_page_protocol), and every connection is closed after its response. Errors
are JSON ``{"ok": false, "error": "..."}`` naming what is accepted; they repeat no text
of the request (a number at most, such as a refused Content-Length).
"""

from __future__ import annotations

import functools
import json
import socket
import threading
import time

import numpy as np
import pandas as pd
import uvicorn

from infra.label_images import store_pair_images
from infra.label_page_app import MAX_BODY_BYTES, build_label_app
from infra.label_page_protocol import LabelPageProtocol
from infra.label_queue import LabelQueue, LabelStoreError
from infra.label_sources import HarvestReport
from infra.shards import RunStore, df_to_parquet_bytes

__all__ = ["MAX_BODY_BYTES", "LabelQueue", "LabelStoreError", "LabelWebServer", "WebLabelSource", "serve",
           "serve_forever"]

# the listen backlog: a burst of clients connecting at once waits here instead of being
# reset (the kernel caps it at net.core.somaxconn)
BACKLOG = 1024
START_TIMEOUT_S = 30.0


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



class LabelWebServer:
    """The labelling app on uvicorn: ``start()`` serves it from a daemon thread (``stop()``
    it, or use the server as a context manager), ``run()`` in the calling thread until
    Ctrl-C. ``page_url`` is what to open in a browser.

    ``read_timeout_s`` bounds the arrival of a request's head and of a POST's whole body
    (408, or closed unanswered); bodies over ``max_body_bytes`` get 413.
    """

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
        self.host, self.port = host, port
        self.queue = LabelQueue(run_store, lease_s, rng)
        self.token = token
        self.read_timeout_s = read_timeout_s
        self.max_body_bytes = max_body_bytes
        self.app = build_label_app(self.queue, token, read_timeout_s, max_body_bytes)
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._bound_port: int | None = None

    @property
    def url(self) -> str:
        if self._bound_port is None:
            raise RuntimeError("the labelling page is not started; call start() first")
        return f"http://{self.host}:{self._bound_port}"

    @property
    def page_url(self) -> str:
        return f"{self.url}/?token={self.token}"

    def _prepare(self) -> tuple[uvicorn.Server, socket.socket]:
        """A bound, listening socket (so a busy port fails here, in the caller) and the
        uvicorn server that will serve it."""
        family = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)[0][0]
        sock = socket.create_server((self.host, self.port), family=family, backlog=BACKLOG)
        config = uvicorn.Config(
            self.app, http=functools.partial(LabelPageProtocol, read_timeout_s=self.read_timeout_s,
                                             max_body_bytes=self.max_body_bytes),
            ws="none", lifespan="on", backlog=BACKLOG, proxy_headers=False, log_config=None, log_level="warning",
            access_log=False,  # the URLs carry the token: never logged
            server_header=False, headers=[("server", "GEARLabels/2.0")], timeout_graceful_shutdown=5)
        self._bound_port = sock.getsockname()[1]
        return uvicorn.Server(config), sock

    def start(self) -> LabelWebServer:
        server, sock = self._prepare()
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="label-web", daemon=True)
        thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                server.should_exit = True
                thread.join(timeout=5)
                sock.close()
                self._bound_port = None
                raise RuntimeError(f"the labelling page did not start on {self.host}:{self.port} within "
                                   f"{START_TIMEOUT_S:g} s (see the log)")
            time.sleep(0.005)
        self._server, self._thread = server, thread
        return self

    def run(self, on_ready=None) -> None:
        """Serve in the calling thread until SIGINT / SIGTERM (uvicorn's handlers: the
        signal is raised again after a graceful shutdown, so Ctrl-C ends as
        KeyboardInterrupt). ``on_ready()`` is called once the socket listens."""
        server, sock = self._prepare()
        if on_ready is not None:
            on_ready()
        try:
            server.run(sockets=[sock])
        finally:
            sock.close()
            self._bound_port = None

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
            self._thread.join(timeout=10)
            self._server = self._thread = None
            self._bound_port = None

    def __enter__(self) -> LabelWebServer:
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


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
    app = LabelWebServer(run, token or secrets.token_urlsafe(16), host, port)

    def announce() -> None:
        print(f"labelling page for run {run_id}: {app.page_url}  ({app.queue.waiting()} pairs waiting; "
              "Ctrl-C stops)", flush=True)

    try:
        app.run(on_ready=announce)
    except KeyboardInterrupt:
        pass
    return 0
