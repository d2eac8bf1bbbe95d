"""Parquet shards of trajectories, comparison requests and labels, on a BlobStore.

Layout under the store root (the same on disk and on S3)::

    runs/<run_id>/trajectories/shard-000000.parquet   one row a env step (immutable)
    runs/<run_id>/requests/<request_id>.parquet       comparison pairs waiting for answers
    runs/<run_id>/labels/<source>-<batch>.parquet     answered comparisons (immutable)
    runs/<run_id>/checkpoints/<kind>-000010.pt        model checkpoints (round 10)
    runs/<run_id>/run.json                            the run's resumable state

A shard is visible only once complete (the store writes objects whole), so a crash
never leaves half a shard; a shard id is never written twice (writing an existing id
is refused), so nothing is read twice. Labels are deduplicated by ``label_id`` on read,
which makes ingestion idempotent (an MTurk label id is ``<assignment id>:<question id>``).
"""

from __future__ import annotations

import io
import json
import re

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from infra.blob_store import BlobStore

LABEL_ANSWERS = ("i", "j", "unknown")
LABEL_COLUMNS = (
    "label_id", "run_id", "request_id", "pair_id", "s_i", "s_j", "goal", "answer",
    "source", "annotator", "hit_id", "assignment_id", "created_at",
)
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,128}$")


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

    # ---- run state ----------------------------------------------------------------
    def read_state(self) -> dict | None:
        key = f"{self.base}/run.json"
        if not self.store.exists(key):
            return None
        return json.loads(self.store.get_bytes(key))

    def write_state(self, state: dict) -> None:
        self.store.put_bytes(f"{self.base}/run.json", json.dumps(state, indent=2, sort_keys=True).encode())

    # ---- trajectory shards -----------------------------------------------------------
    def shard_key(self, shard_id: int) -> str:
        return f"{self.base}/trajectories/shard-{int(shard_id):06d}.parquet"

    def shard_ids(self) -> list[int]:
        ids = []
        for key in self.store.list(f"{self.base}/trajectories/"):
            m = re.search(r"shard-(\d+)\.parquet$", key)
            if m:
                ids.append(int(m.group(1)))
        return sorted(ids)

    def write_shard(self, shard_id: int, df: pd.DataFrame) -> str:
        key = self.shard_key(shard_id)
        if self.store.exists(key):
            raise FileExistsError(f"shard {shard_id} of run {self.run_id} exists already; shards are immutable")
        self.store.put_bytes(key, df_to_parquet_bytes(df))
        return key

    def read_shard(self, shard_id: int) -> pd.DataFrame:
        return parquet_bytes_to_df(self.store.get_bytes(self.shard_key(shard_id)))

    def read_shards(self, ids: list[int] | None = None) -> pd.DataFrame:
        ids = self.shard_ids() if ids is None else ids
        if not ids:
            return pd.DataFrame()
        return pd.concat([self.read_shard(i) for i in ids], ignore_index=True)

    # ---- comparison requests ---------------------------------------------------------
    def write_request(self, request_id: str, pairs: pd.DataFrame) -> str:
        key = f"{self.base}/requests/{_check_name('request id', request_id)}.parquet"
        self.store.put_bytes(key, df_to_parquet_bytes(pairs))
        return key

    def request_ids(self) -> list[str]:
        return [k.rsplit("/", 1)[1][: -len(".parquet")] for k in self.store.list(f"{self.base}/requests/")
                if k.endswith(".parquet")]

    def read_request(self, request_id: str) -> pd.DataFrame:
        return parquet_bytes_to_df(self.store.get_bytes(f"{self.base}/requests/{request_id}.parquet"))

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
            if key not in self._seen_label_keys:
                ids = pq.read_table(io.BytesIO(self.store.get_bytes(key)), columns=["label_id"]).column(0)
                self._known_label_ids.update(ids.to_pylist())
                self._seen_label_keys.add(key)
        return self._known_label_ids

    def label_keys(self) -> list[str]:
        return [k for k in self.store.list(f"{self.base}/labels/") if k.endswith(".parquet")]

    def read_labels(self) -> pd.DataFrame:
        keys = self.label_keys()
        if not keys:
            return empty_labels()
        df = pd.concat([parquet_bytes_to_df(self.store.get_bytes(k)) for k in keys], ignore_index=True)
        return df.drop_duplicates("label_id", keep="first").reset_index(drop=True)

    # ---- checkpoints -----------------------------------------------------------------
    def checkpoint_key(self, kind: str, round_index: int) -> str:
        return f"{self.base}/checkpoints/{_check_name('checkpoint kind', kind)}-{int(round_index):06d}.pt"

    def latest_checkpoint_key(self, kind: str) -> str | None:
        keys = [k for k in self.store.list(f"{self.base}/checkpoints/") if k.rsplit("/", 1)[1].startswith(f"{kind}-")]
        return keys[-1] if keys else None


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
