"""Byte storage with one layout on a local folder or an S3 bucket.

Objects are written whole: locally to a temporary name and then renamed (a reader never
sees half a file); on S3 a PUT makes the object appear whole. Keys are '/'-separated
paths relative to the store's root.

S3 calls are retried by botocore alone, in its ``standard`` retry mode
(``s3_client_config``): each call is tried up to ``S3_MAX_ATTEMPTS`` = 8 times, the first
included (7 retries), on throttling (SlowDown, Throttling, RequestLimitExceeded, HTTP
429, ...), transient errors (RequestTimeout, PriorRequestNotComplete, HTTP 500 / 502 /
503 / 504) and dropped or timed-out connections (connect timeout 5 s, read timeout 60 s
per read), with exponential backoff and jitter (a random wait up to 0.05 s x 2^i, or up
to 1 s x 2^i after throttling, at most 20 s; botocore's retry quota stops retrying when
most calls fail). Anything else (403, 404, a bad request) is raised at once. Listing
pages with boto3's ListObjectsV2 paginator.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Protocol
from urllib.parse import urlparse

from infra.crash_points import crash_point

if TYPE_CHECKING:
    from botocore.config import Config


class BlobStore(Protocol):
    url: str

    def put_bytes(self, key: str, data: bytes) -> None: ...
    def get_bytes(self, key: str) -> bytes: ...
    def exists(self, key: str) -> bool: ...
    def list(self, prefix: str) -> list[str]: ...
    def delete(self, key: str) -> None: ...


class LocalBlobStore:
    """A folder on disk. ``list`` returns keys in sorted order."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root).expanduser().resolve()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"data dir {str(root)!r} cannot be created: {exc.strerror}") from exc
        if not os.access(self.root, os.W_OK | os.R_OK | os.X_OK):
            raise ValueError(f"data dir {str(root)!r} is not readable and writable by this user")
        self.url = str(self.root)

    def _path(self, key: str) -> Path:
        p = (self.root / key).resolve()
        if self.root not in p.parents and p != self.root:
            raise ValueError(f"key {key!r} leaves the store root")
        return p

    def put_bytes(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            crash_point("store.before_rename")
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def get_bytes(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def list(self, prefix: str) -> list[str]:
        base = self._path(prefix) if prefix else self.root
        if not base.exists():
            return []
        out = []
        for p in base.rglob("*"):
            if p.is_file() and not p.name.startswith(".tmp-"):
                out.append(p.relative_to(self.root).as_posix())
        return sorted(out)

    def delete(self, key: str) -> None:
        p = self._path(key)
        if p.exists():
            p.unlink()


S3_MAX_ATTEMPTS = 8  # tries of one S3 call, the first included
S3_CONNECT_TIMEOUT_S = 5.0
S3_READ_TIMEOUT_S = 60.0
S3_MAX_PAGE = 1000  # keys a ListObjectsV2 page holds at most


def s3_client_config(max_attempts: int = S3_MAX_ATTEMPTS) -> Config:
    """botocore's client config for the store: SigV4, the timeouts and the retry policy
    described in the module docstring."""
    from botocore.config import Config

    if not isinstance(max_attempts, int) or isinstance(max_attempts, bool) or max_attempts < 1:
        raise ValueError(f"max_attempts must be an integer >= 1 (tries of one S3 call, the first included), "
                         f"got {max_attempts!r}")
    return Config(signature_version="s3v4", connect_timeout=S3_CONNECT_TIMEOUT_S, read_timeout=S3_READ_TIMEOUT_S,
                  retries={"mode": "standard", "total_max_attempts": max_attempts})


def make_s3_client(endpoint_url: str | None = None, max_attempts: int = S3_MAX_ATTEMPTS, **session_kwargs):
    """A boto3 S3 client with ``s3_client_config``; ``session_kwargs`` go to
    ``boto3.client`` (region_name, aws_access_key_id, ...), else boto3's own chain."""
    import boto3

    return boto3.client("s3", endpoint_url=endpoint_url, config=s3_client_config(max_attempts), **session_kwargs)


class S3BlobStore:
    """An S3 bucket and prefix through boto3 (any S3 API: AWS, MinIO, moto's server).

    Retries are botocore's (``s3_client_config``; see the module docstring) on the client
    made here; a ``client`` handed in keeps its own config (``make_s3_client`` gives one
    with this store's). ``list`` pages with boto3's paginator, ``list_page_size`` keys a
    page.
    """

    def __init__(self, bucket: str, prefix: str = "", client=None, endpoint_url: str | None = None,
                 max_attempts: int = S3_MAX_ATTEMPTS, list_page_size: int = S3_MAX_PAGE) -> None:
        if not isinstance(list_page_size, int) or not 1 <= list_page_size <= S3_MAX_PAGE:
            raise ValueError(f"list_page_size must be an integer from 1 to {S3_MAX_PAGE} (keys a listing page "
                             f"holds), got {list_page_size!r}")
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.client = client or make_s3_client(endpoint_url, max_attempts)
        self.list_page_size = list_page_size
        self.url = f"s3://{bucket}/{self.prefix}".rstrip("/")

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def put_bytes(self, key: str, data: bytes) -> None:
        self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data)

    def get_bytes(self, key: str) -> bytes:
        return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self._key(key))
            return True
        except ClientError as exc:
            if exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") == 404:
                return False
            raise

    def list(self, prefix: str) -> list[str]:
        pages = self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=self._key(prefix), PaginationConfig={"PageSize": self.list_page_size})
        cut = len(self.prefix) + 1 if self.prefix else 0
        return sorted(obj["Key"][cut:] for page in pages for obj in page.get("Contents", []))

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def presigned_url(self, key: str, expires_s: int = 7 * 24 * 3600) -> str:
        return self.client.generate_presigned_url(
            "get_object", Params={"Bucket": self.bucket, "Key": self._key(key)}, ExpiresIn=expires_s
        )


def open_store(location: str, endpoint_url: str | None = None) -> BlobStore:
    """A store from a folder path or an ``s3://bucket/prefix`` URL."""
    if not isinstance(location, (str, os.PathLike)) or not str(location):
        raise ValueError(f"data dir must be a folder path or s3://bucket/prefix, got {location!r}")
    location = str(location)
    if location.startswith("s3://"):
        parsed = urlparse(location)
        if not parsed.netloc:
            raise ValueError(f"S3 data dir {location!r} names no bucket; use s3://bucket/prefix")
        return S3BlobStore(parsed.netloc, parsed.path, endpoint_url=endpoint_url)
    return LocalBlobStore(location)
