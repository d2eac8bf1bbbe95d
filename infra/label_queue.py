"""The queue behind the local labelling page: queued pairs, leases and answers of one run.

``WebLabelSource.request`` (infra.label_web) writes a run's pairs to
``runs/<run>/web/queue/<request_id>.parquet``; a ``LabelQueue`` reads those files,
hands each pair to one annotator at a time (a lease of ``lease_s`` seconds; an expired
lease puts the pair back) and stores every answer as a label at once
(``label_id = "web:<pair_id>"``, so a pair is labelled once). The web app in
infra.label_page_app calls it; it knows nothing of HTTP.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from infra.shards import RunStore, parquet_bytes_to_df

log = logging.getLogger(__name__)


@dataclass
class _Lease:
    lease_id: str
    pair_id: str
    annotator: str
    left: str  # "i" or "j": which state is shown on the left
    expires: float


class LabelStoreError(RuntimeError):
    """An answer's label could not be written to the store (the answer may be sent again)."""


@dataclass(frozen=True)
class Claim:
    """A lease taken for an answer, with the label row to store."""

    lease: _Lease
    label: dict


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
    answer returns "ok" only once its label is stored. ``answer`` is ``claim`` (no IO)
    plus that group commit in the calling thread; an event loop claims, and stores the
    claims' labels with ``store_labels`` in a worker thread of its own.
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
    def refresh_due(self) -> bool:
        """True when the queue folder is to be listed again (``refresh()`` does store IO)
        and no thread is listing it already."""
        return time.monotonic() - self._last_refresh >= self.refresh_s and not self._refresh_lock.locked()

    def refresh(self) -> None:
        """Read queue files written since the last listing, if ``refresh_s`` has passed
        (and no other thread is listing)."""
        self._refresh()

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
    def waiting(self, refresh: bool = True) -> int:
        """Queued pairs not answered yet (leased ones included). ``refresh=False``: no
        store IO, the pairs known so far (a caller that refreshes on its own)."""
        if refresh:
            self._refresh()
        with self.lock:
            return self._waiting

    def next(self, annotator: str, refresh: bool = True) -> dict | None:
        """Lease the next free pair to ``annotator``: image keys with the sides shuffled
        (and ``waiting``, the pairs not answered yet). ``refresh`` as for ``waiting``."""
        if refresh:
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
        claim = self.claim(lease_id, answer, annotator)
        if isinstance(claim, str):
            return claim
        try:
            self._commit(claim.label)
        except BaseException:
            self.release(claim)
            raise
        return "ok"

    def claim(self, lease_id: str, answer: str, annotator: str) -> Claim | str:
        """The first half of ``answer``, without store IO: the lease's pair is taken (no
        second answer, lease or write for it) and its label row made; or why not, as a
        string. Store the label with ``store_labels``, or ``release`` the claim."""
        if answer not in ("left", "right", "unknown"):
            return "answer must be one of left, right, unknown"
        with self.lock:
            lease = self._leases.pop(lease_id, None)
            if lease is None:
                return "lease unknown or expired; fetch the next pair"
            if lease.pair_id in self._answered:
                return "this pair has been answered already"
            self._answered.add(lease.pair_id)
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
        return Claim(lease, label)

    def release(self, claim: Claim) -> None:
        """A claim whose label was not stored: the pair is open again and its lease may retry."""
        lease = claim.lease
        with self.lock:
            self._answered.discard(lease.pair_id)
            self._waiting += 1
            self._leases[lease.lease_id] = lease
            heapq.heappush(self._expiry, (lease.expires, lease.lease_id))  # its entry may be gone

    def store_labels(self, labels: list[dict]) -> None:
        """Write claimed labels as one label shard (store IO; raises what the store raises)."""
        self.run.write_labels(f"web-{uuid.uuid4().hex}", pd.DataFrame(labels))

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
                    self.store_labels([it.row for it in batch])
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

