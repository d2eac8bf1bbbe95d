"""Every run of every env as one ``pyarrow.dataset``: query all the data at once.

A plain ``pyarrow.dataset.dataset(paths)`` takes the schema of the first file it reads,
so scanning Four Rooms shards (``obs_0``, ``obs_1``) together with LoCoBot shards
(``obs_0`` .. ``obs_2``) silently dropped LoCoBot's ``obs_2``. Here the dataset's schema
is the union of every file's (columns a file lacks read as null), and each row carries
its ``run_id`` and ``env`` (the env named by the run's run.json; added to each file as a
constant, so a filter on it skips the other envs' files without opening them)::

    from infra.datasets import trajectories
    ds = trajectories("./gear-data")                         # all runs, all envs
    ds.to_table(filter=pyarrow.dataset.field("env") == "locobot").to_pandas()

Files are read lazily: building the dataset reads each file's footer (its schema) and
each run's run.json, nothing else. Folders and ``s3://bucket/prefix`` data dirs work
alike (S3 through pyarrow's own client, with the same credentials boto3 finds).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from infra.blob_store import BlobStore, S3BlobStore, open_store
from infra.corruption import CorruptFileError
from infra.shards import METADATA_FORMAT, METADATA_KEY

KINDS = ("trajectories", "evaluations", "labels", "requests")


@dataclass(frozen=True)
class StoredRun:
    """One run's files of a kind (store keys) and its env (None: no readable run.json)."""

    run_id: str
    env: str | None
    keys: tuple[str, ...]


def stored_runs(store: BlobStore, kind: str = "trajectories", env: str | None = None) -> list[StoredRun]:
    """The runs under ``store`` that have ``kind`` files (of env ``env`` if given), by run id."""
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r} is not accepted; accepted: {', '.join(KINDS)}")
    files: dict[str, list[str]] = {}
    states: set[str] = set()
    for key in store.list("runs/"):
        parts = key.split("/")
        if len(parts) == 3 and parts[2] == "run.json":
            states.add(parts[1])
        elif len(parts) == 4 and parts[2] == kind and parts[3].endswith(".parquet"):
            files.setdefault(parts[1], []).append(key)
    runs = [StoredRun(run_id, _env_of(store, run_id) if run_id in states else None, tuple(sorted(keys)))
            for run_id, keys in sorted(files.items())]
    if not runs:
        raise ValueError(f"no {kind} files under {store.url}/runs/ (a data dir holds runs/<run id>/{kind}/*.parquet)")
    if env is not None:
        stored = sorted({r.env for r in runs if r.env is not None})
        runs = [r for r in runs if r.env == env]
        if not runs:
            raise ValueError(f"env {env!r}: no run of it has {kind} under {store.url}; "
                             f"envs stored: {', '.join(stored) or 'none'}")
    return runs


def _env_of(store: BlobStore, run_id: str) -> str | None:
    try:
        state = json.loads(store.get_bytes(f"runs/{run_id}/run.json"))
        return state.get("env") or state["config"]["env"]
    except (ValueError, KeyError, TypeError, AttributeError):  # a damaged run.json: its env is unknown
        return None


def dataset(data_dir: str, kind: str = "trajectories", env: str | None = None,
            s3_endpoint_url: str | None = None) -> ds.FileSystemDataset:
    """The ``kind`` files of every run under ``data_dir`` (of env ``env`` if given) as one
    dataset, with the union of their schemas and ``run_id`` and ``env`` columns. Its
    schema metadata (``gear``) maps each run to its env and each env to its facts."""
    store = open_store(data_dir, endpoint_url=s3_endpoint_url)
    runs = stored_runs(store, kind, env)
    fs, root = _filesystem(store)
    fmt = ds.ParquetFileFormat()
    fragments, schemas, facts = [], [], {}
    for run in runs:
        where = ds.field("run_id") == run.run_id
        if run.env is not None:
            where = where & (ds.field("env") == run.env)
        for key in run.keys:
            fragment = fmt.make_fragment(f"{root}/{key}", fs, partition_expression=where)
            try:
                schema = fragment.physical_schema  # reads the footer only
            except (pa.ArrowException, OSError) as exc:
                path = f"{store.url}/{key}"
                raise CorruptFileError(f"{kind} file", path, exc,
                                       f"move it aside (e.g. `mv {path} {path}.corrupt`) to query the rest") from None
            meta = json.loads((schema.metadata or {}).get(METADATA_KEY, b"{}"))
            if run.env is not None and meta.get("env_spec") and run.env not in facts:
                facts[run.env] = meta["env_spec"]
            fragments.append(fragment)
            schemas.append(schema)
    schema = _unified(schemas)
    schema = schema.with_metadata({METADATA_KEY: json.dumps({
        "format": METADATA_FORMAT, "kind": kind, "runs": {r.run_id: r.env for r in runs}, "env_spec": facts,
    }, sort_keys=True).encode()})
    return ds.FileSystemDataset(fragments, schema, fmt, fs)


def trajectories(data_dir: str, env: str | None = None, s3_endpoint_url: str | None = None) -> ds.FileSystemDataset:
    """Every trajectory shard of every run (of ``env``), one row a stored step."""
    return dataset(data_dir, "trajectories", env, s3_endpoint_url)


def evaluations(data_dir: str, env: str | None = None, s3_endpoint_url: str | None = None) -> ds.FileSystemDataset:
    """Every stored evaluation rollout of every run (of ``env``), one row a visited state."""
    return dataset(data_dir, "evaluations", env, s3_endpoint_url)


def labels(data_dir: str, env: str | None = None, s3_endpoint_url: str | None = None) -> ds.FileSystemDataset:
    """Every label shard of every run (of ``env``), one row an answer (not deduplicated:
    a run's reader keeps the first row of each ``label_id``)."""
    return dataset(data_dir, "labels", env, s3_endpoint_url)


def _unified(schemas: list[pa.Schema]) -> pa.Schema:
    """Every column of every schema, in the order of the widest (then first-seen), with
    types promoted where files disagree (an all-null column of one file takes the type
    of another's); ``env`` follows ``run_id``. No per-file metadata."""
    widest_first = sorted(schemas, key=lambda s: -len(s.names))
    unified = pa.unify_schemas([s.remove_metadata() for s in widest_first], promote_options="permissive")
    fields = [f for f in unified if f.name != "env"]
    at = next((i + 1 for i, f in enumerate(fields) if f.name == "run_id"), 0)
    if "run_id" not in unified.names:
        fields.insert(0, pa.field("run_id", pa.string()))
        at = 1
    env = unified.field("env") if "env" in unified.names else pa.field("env", pa.string())
    fields.insert(at, env)
    return pa.schema(fields)


def _filesystem(store: BlobStore) -> tuple[pafs.FileSystem, str]:
    """pyarrow's filesystem for ``store`` and the path of its root there."""
    if isinstance(store, S3BlobStore):
        meta = store.client.meta
        fs = pafs.S3FileSystem(endpoint_override=meta.endpoint_url, region=meta.region_name or "us-east-1")
        return fs, f"{store.bucket}/{store.prefix}".rstrip("/")
    return pafs.LocalFileSystem(), str(store.url)


def write_combined(data: ds.Dataset, out: str | os.PathLike) -> int:
    """Writes ``data`` as one Parquet file at ``out`` (whole: to a temporary name, then
    renamed), batch by batch; returns the rows written."""
    out = Path(out)
    if not out.parent.is_dir():
        raise ValueError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist")
    tmp = out.with_name(f".tmp-{out.name}")
    rows = 0
    try:
        with pq.ParquetWriter(tmp, data.schema, compression="zstd") as writer:
            for batch in data.to_batches():
                writer.write_batch(batch)
                rows += batch.num_rows
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return rows
