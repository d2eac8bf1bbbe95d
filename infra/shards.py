"""Parquet shards of trajectories, comparison requests and labels, on a BlobStore.

Layout under the store root (the same on disk and on S3)::

    runs/<run_id>/trajectories/shard-000007-c001.parquet  round 7 of collector 1: one row a
                                                      env step (immutable)
    runs/<run_id>/requests/<request_id>.parquet       comparison pairs waiting for answers
    runs/<run_id>/unasked/<request_id>.parquet        pairs of a request the source refused or
                                                      failed to take (kept for its retries; not
                                                      a request until a retry succeeds)
    runs/<run_id>/labels/<source>-<batch>.parquet     answered comparisons (immutable)
    runs/<run_id>/evaluations/eval-000010.parquet     every rollout of round 10's evaluation from
                                                      rho_0 (immutable)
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

Every Parquet file written here carries a ``gear`` entry in its schema metadata (JSON,
``file_metadata`` reads it): the kind of file, run id, env and the env's facts (state
names and units, action names and meanings, what a direction means), what each column
means, the code version, and per kind the round and collector (shards), request id
(requests) or label shard name. The env is the one run.json names; files of a run
without a run.json carry ``env`` null. Files written before the metadata existed have
none and read as before.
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
from infra.provenance import code_version

LABEL_ANSWERS = ("i", "j", "unknown")
LABEL_COLUMNS = (
    "label_id", "run_id", "request_id", "pair_id", "s_i", "s_j", "goal", "answer",
    "source", "annotator", "hit_id", "assignment_id", "created_at",
)
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
_SHARD_RE = re.compile(r"shard-(\d+)(?:-c(\d+))?\.parquet$")
_EVAL_RE = re.compile(r"eval-(\d+)\.parquet$")
_STATE_COLUMN_RE = re.compile(r"^(obs|next_obs|goal|subgoal)_(\d+)$")

METADATA_KEY = b"gear"
METADATA_FORMAT = "gear/1"
STATE_PREFIXES = {
    "obs": "state before the action",
    "next_obs": "state after the action",
    "goal": "the commanded task goal (forward goal or initial state)",
    "subgoal": "the sub-goal the policy was commanded",
}
TRAJECTORY_COLUMNS = {
    "run_id": "the run",
    "shard_id": "the round that collected the row",
    "collector": "the collector (robot) that collected it; (shard_id, collector) is one relabelling stream",
    "episode": "episode counter of the run (an episode commands one goal)",
    "step": "step index within the episode",
    "row": "row index within the shard",
    "action": "the discrete action taken (see env_spec.action_meanings)",
    "direction": "0: towards the task goal, 1: back towards the initial state (see env_spec.direction_meanings)",
    "random_exploration": "the action was random (after a stop, nothing reachable, epsilon, warm start)",
    "teleop": "a teleoperated warm-start demo step",
    "oracle_distance": "the env's distance from next_obs to the task goal (for analysis only)",
    "is_success": "next_obs reached the task goal",
    "policy_round": "the round whose checkpoints acted (-1: the warm start, no policy)",
}
LABEL_COLUMN_MEANINGS = {
    "label_id": "unique id of the answer (labels are deduplicated by it on read)",
    "run_id": "the run",
    "request_id": "the comparison request answered",
    "pair_id": "the pair of that request",
    "s_i": "first state of the pair (a list, in env_spec.state_names order)",
    "s_j": "second state of the pair (a list, in env_spec.state_names order)",
    "goal": "the goal both are compared against (a list, in env_spec.state_names order)",
    "answer": "i: s_i is closer to the goal, j: s_j is, unknown: the labeller could not tell",
    "source": "who answered: oracle, web or mturk",
    "annotator": "the answering person or process",
    "hit_id": "the MTurk HIT (empty for other sources)",
    "assignment_id": "the MTurk assignment (empty for other sources)",
    "created_at": "when the answer was stored (UTC)",
}
EVALUATION_COLUMNS = {
    "run_id": "the run",
    "round": "the round whose policy was evaluated",
    "env_steps": "env steps of the run when it was evaluated",
    "mode": ("sampled: actions sampled at the evaluation temperature, greedy: the most likely action, "
             "memory: the most likely action not yet taken from a state the episode is in again"),
    "episode": "the rollout (each starts from its own rho_0 sample)",
    "t": "step of the rollout; row t is the state after t actions",
    "action": "the action taken in this state (null in the rollout's last state)",
    "oracle_distance": "the env's distance from this state to the goal",
    "is_success": "this state reached the goal (the rollout stops there)",
}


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


def df_to_parquet_bytes(df: pd.DataFrame, metadata: dict | None = None) -> bytes:
    """The frame as Parquet; ``metadata`` (JSON-able) goes into the schema metadata
    under ``gear``, beside pandas' own."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata is not None:
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), METADATA_KEY: json.dumps(metadata, sort_keys=True).encode()})
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue()


def file_metadata(source) -> dict | None:
    """The ``gear`` metadata of a Parquet file (bytes, a path or a ``pyarrow.Schema``);
    None for a file written before it existed."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        source = pa.BufferReader(source)
    schema = source if isinstance(source, pa.Schema) else pq.read_schema(source)
    raw = (schema.metadata or {}).get(METADATA_KEY)
    return None if raw is None else json.loads(raw)


def column_meanings(columns, env_facts: dict | None, fixed: dict[str, str]) -> dict[str, str]:
    """What each of ``columns`` means: ``fixed`` for the named ones; state columns
    (``obs_2``) say which dimension they hold and in which unit (from the env's facts)."""
    names = (env_facts or {}).get("state_names") or []
    units = (env_facts or {}).get("state_units") or []
    out = {}
    for col in columns:
        m = _STATE_COLUMN_RE.match(str(col))
        if col in fixed:
            out[col] = fixed[col]
        elif m:
            k = int(m.group(2))
            dim = f"{names[k]} ({units[k]})" if k < len(names) and k < len(units) else f"dimension {k}"
            out[col] = f"{STATE_PREFIXES[m.group(1)]}: {dim}"
    return out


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
        self._env_facts: tuple[str | None, dict | None] | None = None  # (env, its facts), once run.json names them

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

    # ---- file metadata ------------------------------------------------------------------
    def env_facts(self) -> tuple[str | None, dict | None]:
        """(env, the env's facts) of this run, from run.json (read once; (None, None)
        while there is no readable run.json). The facts are this code's (``envs``), or
        run.json's own copy for an env this code does not have."""
        if self._env_facts is not None:
            return self._env_facts
        try:
            state = self.read_state()
        except CorruptFileError:  # the metadata is descriptive: it never stops a write
            state = None
        env = (state or {}).get("env") or (state or {}).get("config", {}).get("env")
        if env is None:
            return None, None
        try:
            from envs import env_spec

            facts = env_spec(env).facts()
        except (ValueError, ImportError):
            facts = state.get("env_spec")
        self._env_facts = (env, facts)
        return self._env_facts

    def file_metadata(self, kind: str, columns, fixed: dict[str, str], **extra) -> dict:
        """The ``gear`` schema metadata of a file of ``kind`` with ``columns``."""
        env, facts = self.env_facts()
        return {"format": METADATA_FORMAT, "kind": kind, "run_id": self.run_id, "env": env, "env_spec": facts,
                "columns": column_meanings(columns, facts, fixed), "code_version": code_version(), **extra}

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
        meta = self.file_metadata("trajectories", df.columns, TRAJECTORY_COLUMNS, round=int(key.round),
                                  collector=int(key.collector))
        self.store.put_bytes(path, df_to_parquet_bytes(df, meta))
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
        meta = self.file_metadata("requests", pairs.columns, LABEL_COLUMN_MEANINGS, request_id=request_id)
        self.store.put_bytes(key, df_to_parquet_bytes(pairs, meta))
        return key

    def request_ids(self) -> list[str]:
        return [k.rsplit("/", 1)[1][: -len(".parquet")] for k in self.store.list(f"{self.base}/requests/")
                if k.endswith(".parquet")]

    def read_request(self, request_id: str) -> pd.DataFrame:
        key = f"{self.base}/requests/{request_id}.parquet"
        return self._decode_parquet(key, self.store.get_bytes(key))

    def write_unasked(self, request_id: str, pairs: pd.DataFrame) -> str:
        """The pairs of a request the label source refused or failed to take: kept so a
        later round asks the same pairs again; ``request_ids`` does not list them."""
        key = f"{self.base}/unasked/{_check_name('request id', request_id)}.parquet"
        meta = self.file_metadata("unasked", pairs.columns, LABEL_COLUMN_MEANINGS, request_id=request_id)
        self.store.put_bytes(key, df_to_parquet_bytes(pairs, meta))
        return key

    def has_unasked(self, request_id: str) -> bool:
        return self.store.exists(f"{self.base}/unasked/{_check_name('request id', request_id)}.parquet")

    def read_unasked(self, request_id: str) -> pd.DataFrame:
        key = f"{self.base}/unasked/{_check_name('request id', request_id)}.parquet"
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
        meta = self.file_metadata("labels", LABEL_COLUMNS, LABEL_COLUMN_MEANINGS, name=name)
        self.store.put_bytes(key, df_to_parquet_bytes(fresh[list(LABEL_COLUMNS)], meta))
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

    # ---- evaluation rollouts -----------------------------------------------------------
    def evaluation_key(self, round_index: int) -> str:
        return f"{self.base}/evaluations/eval-{int(round_index):06d}.parquet"

    def has_evaluation(self, round_index: int) -> bool:
        return self.store.exists(self.evaluation_key(round_index))

    def evaluation_rounds(self) -> list[int]:
        """The rounds whose evaluation rollouts are stored."""
        return sorted(int(m.group(1)) for k in self.store.list(f"{self.base}/evaluations/")
                      if (m := _EVAL_RE.search(k)))

    def write_evaluation(self, round_index: int, rollouts: pd.DataFrame, **extra) -> str:
        """Stores round ``round_index``'s evaluation rollouts (once: they are immutable);
        ``extra`` goes into the file's metadata."""
        key = self.evaluation_key(round_index)
        if self.store.exists(key):
            raise FileExistsError(f"the evaluation of round {round_index} of run {self.run_id} exists already; "
                                  "evaluation rollouts are immutable")
        meta = self.file_metadata("evaluations", rollouts.columns, EVALUATION_COLUMNS, round=int(round_index), **extra)
        self.store.put_bytes(key, df_to_parquet_bytes(rollouts, meta))
        return key

    def read_evaluation(self, round_index: int) -> pd.DataFrame:
        """Round ``round_index``'s evaluation rollouts (read once per process)."""
        return self._read_immutable(self.evaluation_key(round_index))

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
    return {"trajectories": "trajectory shard", "labels": "label shard", "requests": "comparison request",
            "unasked": "comparison request not asked yet",
            "evaluations": "evaluation rollouts file"}.get(folder, "file")


def _consequence_of(key: str) -> str:
    folder = key.rsplit("/", 2)[-2]
    return {
        "trajectories": "the run goes on without that shard's steps (a round not completed yet collects it again)",
        "labels": "the run goes on without those labels",
        "requests": "the round's comparisons are asked again if the round is not completed yet",
        "unasked": "the run goes on without asking those comparisons again",
        "evaluations": "the run goes on without that evaluation's rollouts (its metrics are kept in MLflow)",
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
