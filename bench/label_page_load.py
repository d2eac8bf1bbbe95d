"""The local labelling page under load: concurrent leases and answers from 127.0.0.1.

Each repeat builds a fresh temporary run with ``2 * n`` queued pairs, starts the page
(``infra.label_web.serve``) and fires, from ``n`` threads at once (one connection each,
released together by a barrier):

1. ``n`` concurrent ``GET /api/next`` (lease requests; their wait is timed), then
2. ``n`` concurrent ``POST /api/answer`` (one per pair leased in 1) together with
   ``n`` more concurrent lease requests (the mixed load: writes and leases at once).

It prints, per phase, how many requests got OK / 409 conflict / connection reset /
5xx / other, the lease wait median and p99, and how many label rows the store holds
(each answered pair must be stored exactly once). Image keys are fake unless
``--render`` (the page's images are not fetched here).

    python bench/label_page_load.py [--n 200] [--repeats 5] [--render] [--client-timeout 90]
"""

from __future__ import annotations

import argparse
import http.client
import json
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pandas as pd

from infra.blob_store import LocalBlobStore
from infra.label_web import serve
from infra.shards import RunStore, df_to_parquet_bytes, parquet_bytes_to_df

TOKEN = "bench-token-0123456789"


def build_run(root: str, n_pairs: int, render: bool = False) -> RunStore:
    """A run whose web queue holds ``n_pairs`` pairs (request ``r0``)."""
    run = RunStore(LocalBlobStore(root), "load-run")
    rng = np.random.default_rng(0)
    st = rng.uniform(-0.55, 0.55, size=(n_pairs, 3, 2))
    pairs = pd.DataFrame({"pair_id": [f"p{k:05d}" for k in range(n_pairs)], "s_i": st[:, 0].tolist(),
                          "s_j": st[:, 1].tolist(), "goal": st[:, 2].tolist(), "request_id": "r0"})
    if render:
        from envs import make_env
        from infra.label_web import WebLabelSource

        WebLabelSource(make_env("four_rooms")).request(run, "r0", pairs)
        return run
    fake = lambda kind: [f"{run.base}/images/{kind}{k:039d}.png" for k in range(n_pairs)]  # noqa: E731
    queued = pairs.assign(goal_key=fake("a"), i_key=fake("b"), j_key=fake("c"))
    run.store.put_bytes(f"{run.base}/web/queue/r0.parquet", df_to_parquet_bytes(queued))
    return run


def stored_label_rows(run: RunStore) -> tuple[int, int]:
    """(label rows over all label shards, distinct label ids): raw, not de-duplicated."""
    ids: list[str] = []
    for key in run.label_keys():
        ids += parquet_bytes_to_df(run.store.get_bytes(key))["label_id"].tolist()
    return len(ids), len(set(ids))


def _request(port: int, method: str, path: str, body: bytes | None, timeout: float) -> tuple[str, float, dict]:
    """One request on a fresh connection: (outcome, seconds, JSON body or {})."""
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        headers = {"Content-Type": "application/json"} if body is not None else {}
        conn.request(method, path, body=body, headers=headers)
        resp = conn.getresponse()
        data = resp.read()
        status = resp.status
    except (ConnectionResetError, BrokenPipeError, ConnectionAbortedError, ConnectionRefusedError,
            http.client.RemoteDisconnected):
        return "reset", time.perf_counter() - t0, {}
    except TimeoutError:
        return "timeout", time.perf_counter() - t0, {}
    finally:
        conn.close()
    dt = time.perf_counter() - t0
    payload = json.loads(data) if data.startswith(b"{") else {}
    if status == 200:
        return "ok", dt, payload
    if status == 409:
        return "conflict", dt, payload
    return ("5xx" if status >= 500 else f"http{status}"), dt, payload


def fire(calls: list[tuple[str, str, bytes | None]], port: int, timeout: float) -> list[tuple[str, float, dict]]:
    """All ``calls`` at once, one thread and one connection each."""
    barrier = threading.Barrier(len(calls))

    def one(call):
        barrier.wait()
        return _request(port, *call, timeout)

    with ThreadPoolExecutor(max_workers=len(calls)) as pool:
        return list(pool.map(one, calls))


def _lease_calls(n: int, tag: str) -> list[tuple[str, str, None]]:
    return [("GET", f"/api/next?token={TOKEN}&annotator={tag}{k}", None) for k in range(n)]


def _summary(results: list[tuple[str, float, dict]]) -> str:
    counts = Counter(r[0] for r in results)
    return " ".join(f"{k}={counts.get(k, 0)}" for k in ("ok", "conflict", "reset", "5xx", "timeout")) + (
        "".join(f" {k}={v}" for k, v in sorted(counts.items()) if k.startswith("http")))


def _waits(results) -> str:
    w = np.array([r[1] for r in results])
    return f"median={np.median(w) * 1000:.0f}ms p99={np.percentile(w, 99) * 1000:.0f}ms max={w.max() * 1000:.0f}ms"


def one_repeat(n: int, render: bool, timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        run = build_run(tmp, 2 * n, render)
        with serve(run, TOKEN) as app:
            port = int(app.url.rsplit(":", 1)[1])
            t0 = time.perf_counter()
            leases = fire(_lease_calls(n, "a"), port, timeout)
            t_lease = time.perf_counter() - t0
            got = [r[2]["lease_id"] for r in leases if r[0] == "ok" and r[2].get("lease_id")]
            answers = [("POST", f"/api/answer?token={TOKEN}",
                        json.dumps({"lease_id": lid, "answer": ("left", "right", "unknown")[k % 3],
                                    "annotator": f"a{k}"}).encode()) for k, lid in enumerate(got)]
            t0 = time.perf_counter()
            mixed = fire(answers + _lease_calls(n, "b"), port, timeout)
            t_mixed = time.perf_counter() - t0
        rows, distinct = stored_label_rows(run)
        shards = len(run.label_keys())
    answered, leased2 = mixed[: len(answers)], mixed[len(answers):]
    print(f"  leases x{n}:            {_summary(leases)}  wait {_waits(leases)}  ({t_lease:.2f}s)")
    print(f"  answers x{len(answers)} (mixed):  {_summary(answered)}  wait {_waits(answered)}")
    print(f"  leases x{n} (mixed):    {_summary(leased2)}  wait {_waits(leased2)}  ({t_mixed:.2f}s both)")
    ok_answers = sum(r[0] == "ok" for r in answered)
    print(f"  labels stored: {rows} rows, {distinct} distinct ids, in {shards} label shards "
          f"(answers OK: {ok_answers})")
    return {"leases": leases + leased2, "answers": answered, "rows": rows, "distinct": distinct,
            "ok_answers": ok_answers}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=200, help="concurrent requests per burst (default 200)")
    ap.add_argument("--repeats", type=int, default=1, help="fresh run + server per repeat (e.g. 5)")
    ap.add_argument("--render", action="store_true", help="render real pair images (four_rooms) for the queue")
    ap.add_argument("--client-timeout", type=float, default=90.0, help="client socket timeout, s (default 90)")
    args = ap.parse_args(argv)
    allr = []
    for rep in range(args.repeats):
        print(f"repeat {rep + 1}/{args.repeats}: n={args.n}")
        allr.append(one_repeat(args.n, args.render, args.client_timeout))
    leases = [r for x in allr for r in x["leases"]]
    answers = [r for x in allr for r in x["answers"]]
    print(f"all repeats: leases {_summary(leases)} wait {_waits(leases)}")
    print(f"             answers {_summary(answers)} wait {_waits(answers)}")
    exact = all(x["rows"] == x["distinct"] == x["ok_answers"] for x in allr)
    print(f"             every OK answer stored exactly once: {exact}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
