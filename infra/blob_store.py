"""Byte storage with one layout on a local folder or an S3 bucket.

Objects are written whole: locally to a temporary name and then renamed (a reader never
sees half a file); on S3 a PUT makes the object appear whole. Keys are '/'-separated
paths relative to the store's root.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Protocol
from urllib.parse import urlparse

from infra.crash_points import crash_point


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


class S3BlobStore:
    """An S3 bucket and prefix through boto3 (any S3 API: AWS, MinIO, moto's server).

    Transient errors (throttling, 5xx, dropped connections) are retried by botocore's
    adaptive retry mode plus a bounded retry of our own around each call.
    """

    def __init__(self, bucket: str, prefix: str = "", client=None, endpoint_url: str | None = None,
                 retries: int = 4) -> None:
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.client = client or boto3.client(
            "s3", endpoint_url=endpoint_url,
            config=Config(signature_version="s3v4", retries={"max_attempts": 8, "mode": "adaptive"}),
        )
        self.retries = retries
        self.url = f"s3://{bucket}/{self.prefix}".rstrip("/")

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def _call(self, fn, **kwargs):
        from botocore.exceptions import ClientError, ConnectionError as BotoConnectionError

        for attempt in range(self.retries + 1):
            try:
                return fn(**kwargs)
            except ClientError as exc:
                code = exc.response.get("Error", {}).get("Code", "")
                status = exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0)
                if attempt == self.retries or not (status >= 500 or code in {"SlowDown", "Throttling", "RequestTimeout"}):
                    raise
            except BotoConnectionError:
                if attempt == self.retries:
                    raise
            time.sleep(min(2.0, 0.1 * 2**attempt))

    def put_bytes(self, key: str, data: bytes) -> None:
        self._call(self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=data)

    def get_bytes(self, key: str) -> bytes:
        return self._call(self.client.get_object, Bucket=self.bucket, Key=self._key(key))["Body"].read()

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self._call(self.client.head_object, Bucket=self.bucket, Key=self._key(key))
            return True
        except ClientError as exc:
            if exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") == 404:
                return False
            raise

    def list(self, prefix: str) -> list[str]:
        full = self._key(prefix)
        keys: list[str] = []
        token = None
        while True:
            kwargs = {"Bucket": self.bucket, "Prefix": full}
            if token:
                kwargs["ContinuationToken"] = token
            resp = self._call(self.client.list_objects_v2, **kwargs)
            for obj in resp.get("Contents", []):
                k = obj["Key"]
                keys.append(k[len(self.prefix) + 1 :] if self.prefix else k)
            if not resp.get("IsTruncated"):
                break
            token = resp["NextContinuationToken"]
        return sorted(keys)

    def delete(self, key: str) -> None:
        self._call(self.client.delete_object, Bucket=self.bucket, Key=self._key(key))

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
