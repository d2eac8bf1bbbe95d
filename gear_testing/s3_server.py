"""Test helpers: moto's S3 server and the local MTurk server, both on 127.0.0.1,
started by the tests themselves and stopped after (use as context managers)."""

from __future__ import annotations

import contextlib
import socket
import uuid

FAKE_KEY_ID = "testing"
FAKE_SECRET = "testing"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def moto_s3_server():
    """Yields the endpoint URL of a moto S3 server running in a thread."""
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


def s3_store(endpoint: str, key_id: str = FAKE_KEY_ID, secret: str = FAKE_SECRET, bucket: str | None = None):
    """A fresh bucket on the moto server, as an S3BlobStore."""
    import boto3

    from infra.blob_store import S3BlobStore

    bucket = bucket or f"gear-test-{uuid.uuid4().hex[:8]}"
    client = boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1",
                          aws_access_key_id=key_id, aws_secret_access_key=secret)
    client.create_bucket(Bucket=bucket)
    return S3BlobStore(bucket, "gear", client=client)


def mturk_client(endpoint: str, key_id: str = FAKE_KEY_ID, secret: str = FAKE_SECRET):
    """The unchanged boto3 mturk client, pointed at a local endpoint."""
    import boto3

    return boto3.client("mturk", endpoint_url=endpoint, region_name="us-east-1",
                        aws_access_key_id=key_id, aws_secret_access_key=secret)
