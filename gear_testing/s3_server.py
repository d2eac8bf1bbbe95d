"""moto's S3 server on 127.0.0.1 (started and stopped by whoever uses it: a context
manager) and fresh buckets on it as S3BlobStores."""

from __future__ import annotations

import contextlib
import logging
import socket
import uuid

from gear_testing import FAKE_KEY_ID, FAKE_SECRET
from infra.blob_store import S3_MAX_ATTEMPTS, S3_MAX_PAGE, S3BlobStore, make_s3_client


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def moto_s3_server():
    """Yields the endpoint URL of a moto S3 server running in a thread (werkzeug's log of
    every request is silenced: warnings and errors still show)."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


def s3_store(endpoint: str, key_id: str = FAKE_KEY_ID, secret: str = FAKE_SECRET, bucket: str | None = None,
             max_attempts: int = S3_MAX_ATTEMPTS, list_page_size: int = S3_MAX_PAGE) -> S3BlobStore:
    """A fresh bucket on the moto server, as an S3BlobStore whose client has the store's
    own config (``infra.blob_store.make_s3_client``: timeouts, botocore's retries)."""
    bucket = bucket or f"gear-test-{uuid.uuid4().hex[:8]}"
    client = make_s3_client(endpoint, max_attempts, region_name="us-east-1", aws_access_key_id=key_id,
                            aws_secret_access_key=secret)
    client.create_bucket(Bucket=bucket)
    return S3BlobStore(bucket, "gear", client=client, list_page_size=list_page_size)
