"""Parquet shards of trajectories, comparison requests and labels, on a BlobStore.

Layout under the store root (the same on disk and on S3)::

    runs/<run_id>/trajectories/shard-000007-c001.parquet  round 7 of collector 1: one row a
                                                      env step (immutable)
    runs/<run_id>/requests/<request_id>.parquet       comparison pairs waiting for answers
    runs/<run_id>/labels/<source>-<batch>.parquet     answered comparisons (immutable)
    runs/<run_id>/checkpoints/<kind>-000010.pt        model checkpoints (round 10)
    runs/<run_id>/records/<task>-000010[-c001].json   what a finished task measured (written
                                                      just before its output, so a task skipped on
                                                      resume returns the same metrics)
    runs/<run_id>/records/round-000010.json           a finished round's metrics, as logged to
                                                      MLflow (logged again only if MLflow lacks them)
    runs/<run_id>/run.json                            the run's resumable state

A shard is keyed (round, collector): each collector (robot) of a run writes one shard a
round. Runs stored before collectors existed have ``shard-000007.parquet`` names: they
read as collector 0 of that round, so old runs load and resume unchanged. A shard is
visible only once complete (the store writes objects whole), so a crash never leaves
half a shard; a shard key is never written twice (writing an existing key is refused),
so nothing is read twice. Shards are immutable, so a process keeps the ones it has read
(``ImmutableCache``) and reads each at most once. Labels are deduplicated by ``label_id`` on read,
which makes ingestion idempotent (an MTurk label id is ``<assignment id>:<question id>``).
"""

from __future__ import annotations

import io
import json
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from infra.blob_store import BlobStore
from infra.corruption import CorruptFileError, move_aside_hint

LABEL_ANSWERS = ("i", "j", "unknown")
LABEL_COLUMNS = (
    "label_id", "run_id", "request_id", "pair_id", "s_i", "s_j", "goal", "answer",
    "source", "annotator", "hit_id", "assignment_id", "created_at",
)
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
_SHARD_RE = re.compile(r"shard-(\d+)(?:-c(\d+))?\.parquet$")


@dataclass(frozen=True, order=True)
class ShardKey:
    """One trajectory shard: what ``collector`` collected in round ``round``."""

    round: int
    collector: int = 0

    def __str__(self) -> str:
        return f"round {self.round} collector {self.collector}"


class ImmutableCache:
    """Frames of immutable objects (shards, label shards) this process has read, by
    store and key, up to ``max_bytes`` (least recently used out first). A long run
    reads each shard once instead of every round; thread-safe."""

    def __init__(self, max_bytes: int = 1 << 30) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, str], tuple[pd.DataFrame, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, store_url: str, key: str) -> pd.DataFrame | None:
        with self._lock:
            item = self._items.get((store_url, key))
            if item is None:
                return None
            self._items.move_to_end((store_url, key))
            return item[0]

    def put(self, store_url: str, key: str, df: pd.DataFrame) -> None:
        size = int(df.memory_usage(index=False, deep=False).sum())
        with self._lock:
            if (store_url, key) in self._items or size > self.max_bytes:
                return
            self._items[(store_url, key)] = (df, size)
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, (_, old) = self._items.popitem(last=False)
                self._bytes -= old


SHARD_CACHE = ImmutableCache()


def _check_name(kind: str, value: str) -> str:
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise ValueError(f"{kind} {value!r} is not accepted: use 1-128 letters, digits, '.', '_' or '-'")
    return value


def df_to_parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), buf, compression="zstd")
    return buf.getvalue()


def parquet_bytes_to_df(data: bytes) -> pd.DataFrame:
    return pq.read_table(io.BytesIO(data)).to_pandas()


def state_columns(prefix: str, dim: int) -> list[str]:
    return [f"{prefix}_{k}" for k in range(dim)]


class RunStore:
    """Everything one run keeps in storage."""

    def __init__(self, store: BlobStore, run_id: str) -> None:
        self.store = store
        self.run_id = _check_name("run id", run_id)
        self.base = f"runs/{run_id}"
        self._seen_label_keys: set[str] = set()  # label shards already read (shards are immutable)
        self._known_label_ids: set[str] = set()  # the ids in them
        self._shard_paths: dict[ShardKey, str] = {}  # shard key -> its path, as found so far

    # ---- run state ----------------------------------------------------------------
    def path_of(self, key: str) -> str:
        """Where ``key`` is, as a user would type it (folder path or s3:// URL)."""
        return f"{self.store.url}/{key}"

    def read_state(self) -> dict | None:
        key = f"{self.base}/run.json"
        if not self.store.exists(key):
            return None
        try:
            state = json.loads(self.store.get_bytes(key))
            if not isinstance(state, dict) or not {"config", "mlflow_run_id"} <= set(state):
                raise ValueError("not a run state (it needs 'config' and 'mlflow_run_id')")
            return state
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            raise CorruptFileError("run state", self.path_of(key), exc,
                                   "restore it from a backup (it holds the config, the MLflow run id and the rounds "
                                   "done), or start the run again under a new run id; nothing was changed") from None

    def write_state(self, state: dict) -> None:
        self.store.put_bytes(f"{self.base}/run.json", json.dumps(state, indent=2, sort_keys=True).encode())

    # ---- trajectory shards -----------------------------------------------------------
    def shard_key(self, key: ShardKey) -> str:
        """Where shard ``key`` is (its legacy name if the run has one for it)."""
        return self._shard_paths.get(key) or self._new_shard_path(key)

    def _new_shard_path(self, key: ShardKey) -> str:
        return f"{self.base}/trajectories/shard-{int(key.round):06d}-c{int(key.collector):03d}.parquet"

    def shards(self) -> list[ShardKey]:
        """Every stored shard, by (round, collector)."""
        found: dict[ShardKey, str] = {}
        for path in self.store.list(f"{self.base}/trajectories/"):
            m = _SHARD_RE.search(path)
            if m:
                found[ShardKey(int(m.group(1)), int(m.group(2) or 0))] = path
        self._shard_paths.update(found)
        return sorted(found)

    def shard_rounds(self) -> list[int]:
        """The rounds that have at least one shard."""
        return sorted({k.round for k in self.shards()})

    def has_shard(self, key: ShardKey) -> bool:
        if key in self._shard_paths or self.store.exists(self._new_shard_path(key)):
            return True
        return key.collector == 0 and self.store.exists(f"{self.base}/trajectories/shard-{int(key.round):06d}.parquet")

    def write_shard(self, key: ShardKey, df: pd.DataFrame) -> str:
        if self.has_shard(key):
            raise FileExistsError(f"shard {key} of run {self.run_id} exists already; shards are immutable")
        path = self._new_shard_path(key)
        self.store.put_bytes(path, df_to_parquet_bytes(df))
        self._shard_paths[key] = path
        return path

    def read_shard(self, key: ShardKey) -> pd.DataFrame:
        """The shard's rows (read once per process; do not change the frame)."""
        if key not in self._shard_paths and not self.store.exists(self._new_shard_path(key)):
            self.shards()  # a legacy name, or written by another process since
        return self._read_immutable(self.shard_key(key))

    def read_shards(self, keys: list[ShardKey] | None = None) -> pd.DataFrame:
        keys = self.shards() if keys is None else keys
        if not keys:
            return pd.DataFrame()
        return pd.concat([self.read_shard(k) for k in keys], ignore_index=True)

    # ---- comparison requests ---------------------------------------------------------
    def write_request(self, request_id: str, pairs: pd.DataFrame) -> str:
        key = f"{self.base}/requests/{_check_name('request id', request_id)}.parquet"
        self.store.put_bytes(key, df_to_parquet_bytes(pairs))
        return key

    def request_ids(self) -> list[str]:
        return [k.rsplit("/", 1)[1][: -len(".parquet")] for k in self.store.list(f"{self.base}/requests/")
                if k.endswith(".parquet")]

    def read_request(self, request_id: str) -> pd.DataFrame:
        key = f"{self.base}/requests/{request_id}.parquet"
        return self._decode_parquet(key, self.store.get_bytes(key))

    # ---- labels ------------------------------------------------------------------------
    def write_labels(self, name: str, labels: pd.DataFrame) -> str | None:
        """Write a label shard; labels whose id is already stored are dropped first."""
        if labels.empty:
            return None
        validate_labels(labels)
        known = self.known_label_ids()
        fresh = labels[~labels["label_id"].isin(known)].drop_duplicates("label_id")
        if fresh.empty:
            return None
        key = f"{self.base}/labels/{_check_name('label shard name', name)}.parquet"
        if self.store.exists(key):
            raise FileExistsError(f"label shard {name!r} exists already in run {self.run_id}")
        self.store.put_bytes(key, df_to_parquet_bytes(fresh[list(LABEL_COLUMNS)]))
        self._seen_label_keys.add(key)
        self._known_label_ids.update(fresh["label_id"])
        return key

    def known_label_ids(self) -> set[str]:
        """Every stored label id; reads only the label shards this object has not seen
        (a labelling page writes a shard per answer, so re-reading all would be quadratic).
        The set is this object's own, kept up to date in place: read it, do not change it."""
        for key in self.label_keys():
            if key not in self._seen_label_keys:  # label shards are immutable: read once per process
                self._known_label_ids.update(self._read_immutable(key)["label_id"])
                self._seen_label_keys.add(key)
        return self._known_label_ids

    def label_keys(self) -> list[str]:
        return [k for k in self.store.list(f"{self.base}/labels/") if k.endswith(".parquet")]

    def read_labels(self) -> pd.DataFrame:
        keys = self.label_keys()
        if not keys:
            return empty_labels()
        df = pd.concat([self._read_immutable(k) for k in keys], ignore_index=True)
        return df.drop_duplicates("label_id", keep="first").reset_index(drop=True)

    def _read_immutable(self, key: str) -> pd.DataFrame:
        """A trajectory or label shard's frame, read from the store once per process."""
        df = SHARD_CACHE.get(self.store.url, key)
        if df is None:
            df = self._decode_parquet(key, self.store.get_bytes(key))
            SHARD_CACHE.put(self.store.url, key, df)
        return df

    def _decode_parquet(self, key: str, data: bytes) -> pd.DataFrame:
        try:
            return parquet_bytes_to_df(data)
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise CorruptFileError(_kind_of(key), self.path_of(key), exc, move_aside_hint(self.path_of(key), _consequence_of(key))) from None

    # ---- task and round records ------------------------------------------------------
    def record_key(self, name: str) -> str:
        return f"{self.base}/records/{_check_name('record name', name)}.json"

    def write_record(self, name: str, payload: dict) -> None:
        self.store.put_bytes(self.record_key(name), json.dumps(payload, sort_keys=True).encode())

    def read_record(self, name: str) -> dict | None:
        key = self.record_key(name)
        if not self.store.exists(key):
            return None
        try:
            payload = json.loads(self.store.get_bytes(key))
            if not isinstance(payload, dict):
                raise ValueError("not a JSON object")
            return payload
        except ValueError as exc:
            raise CorruptFileError("task record", self.path_of(key), exc, move_aside_hint(
                self.path_of(key), "a round not completed yet runs its task again")) from None

    # ---- checkpoints -----------------------------------------------------------------
    def checkpoint_key(self, kind: str, round_index: int) -> str:
        return f"{self.base}/checkpoints/{_check_name('checkpoint kind', kind)}-{int(round_index):06d}.pt"

    def latest_checkpoint_key(self, kind: str) -> str | None:
        keys = [k for k in self.store.list(f"{self.base}/checkpoints/") if k.rsplit("/", 1)[1].startswith(f"{kind}-")]
        return keys[-1] if keys else None


def _kind_of(key: str) -> str:
    folder = key.rsplit("/", 2)[-2]
    return {"trajectories": "trajectory shard", "labels": "label shard", "requests": "comparison request"}.get(folder, "file")


def _consequence_of(key: str) -> str:
    folder = key.rsplit("/", 2)[-2]
    return {
        "trajectories": "the run goes on without that shard's steps (a round not completed yet collects it again)",
        "labels": "the run goes on without those labels",
        "requests": "the round's comparisons are asked again if the round is not completed yet",
    }.get(folder, "the run goes on without it")


def empty_labels() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=object) for c in LABEL_COLUMNS})


def validate_labels(labels: pd.DataFrame) -> None:
    missing = [c for c in LABEL_COLUMNS if c not in labels.columns]
    if missing:
        raise ValueError(f"labels lack columns {missing}; a label shard needs {list(LABEL_COLUMNS)}")
    bad = sorted(set(labels["answer"]) - set(LABEL_ANSWERS))
    if bad:
        raise ValueError(f"label answers {bad} are not accepted; accepted: {list(LABEL_ANSWERS)}")


def labels_to_arrays(labels: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(s_i, s_j, goal, y) for answered labels: y = 1 when s_i is closer, 0 when s_j is.
    "unknown" answers carry no label and are dropped here."""
    known = labels[labels["answer"].isin(["i", "j"])]
    if known.empty:
        return (np.zeros((0, 0)),) * 3 + (np.zeros(0),)
    s_i = np.stack(known["s_i"].map(np.asarray).to_list()).astype(np.float64)
    s_j = np.stack(known["s_j"].map(np.asarray).to_list()).astype(np.float64)
    goal = np.stack(known["goal"].map(np.asarray).to_list()).astype(np.float64)
    y = (known["answer"] == "i").to_numpy(dtype=np.float64)
    return s_i, s_j, goal, y
