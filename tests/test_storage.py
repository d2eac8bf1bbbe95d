"""Shard and label storage, the same on a local folder and on S3 (moto's server); S3
calls retried by botocore against a local endpoint that fails on purpose."""

import threading
from http.server import BaseHTTPRequestHandler

import botocore.exceptions
import numpy as np
import pandas as pd
import pytest

from gear_testing.background_http import BackgroundHTTPServer
from gear_testing.s3_server import free_port, s3_store
from infra.blob_store import S3_MAX_ATTEMPTS, LocalBlobStore, S3BlobStore, make_s3_client, open_store
from infra.shards import RunStore, ShardKey, labels_to_arrays


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path, s3_endpoint):
    if request.param == "local":
        return LocalBlobStore(tmp_path)
    return s3_store(s3_endpoint)


def _labels(ids, answer="i"):
    return pd.DataFrame({
        "label_id": ids, "run_id": "r", "request_id": "q", "pair_id": ids,
        "s_i": [[0.0, 0.1]] * len(ids), "s_j": [[0.2, 0.3]] * len(ids), "goal": [[0.25, 0.25]] * len(ids),
        "answer": answer, "source": "oracle", "annotator": "oracle", "hit_id": "", "assignment_id": "",
        "created_at": pd.Timestamp("2026-12-13", tz="UTC"),
    })


def test_shards_are_immutable_and_listed_in_order(store):
    run = RunStore(store, "run-1")
    df = pd.DataFrame({"obs_0": np.arange(5.0), "action": np.arange(5)})
    for r, c in ((2, 0), (0, 1), (0, 0), (1, 0)):
        run.write_shard(ShardKey(r, c), df.assign(shard_id=r, collector=c))
    assert run.shards() == [ShardKey(0, 0), ShardKey(0, 1), ShardKey(1, 0), ShardKey(2, 0)]
    assert run.shard_rounds() == [0, 1, 2]
    assert store.list("runs/run-1/trajectories/")[1] == "runs/run-1/trajectories/shard-000000-c001.parquet"
    with pytest.raises(FileExistsError, match="shard round 1 collector 0 of run run-1 exists already"):
        run.write_shard(ShardKey(1, 0), df)
    pd.testing.assert_frame_equal(run.read_shard(ShardKey(0, 1)), df.assign(shard_id=0, collector=1))
    assert len(run.read_shards()) == 20


def test_shards_named_before_collectors_read_as_collector_0(store):
    """A run stored with the old layout (``shard-000003.parquet``) lists, reads and
    refuses a second write of those shards as collector 0's."""
    from infra.shards import df_to_parquet_bytes

    run = RunStore(store, "old-run")
    df = pd.DataFrame({"obs_0": np.arange(3.0), "shard_id": 3})
    store.put_bytes("runs/old-run/trajectories/shard-000003.parquet", df_to_parquet_bytes(df))
    fresh = RunStore(store, "old-run")  # another process: nothing found yet
    assert fresh.has_shard(ShardKey(3, 0)) and not fresh.has_shard(ShardKey(3, 1))
    pd.testing.assert_frame_equal(fresh.read_shard(ShardKey(3)), df)
    with pytest.raises(FileExistsError, match="shard round 3 collector 0 of run old-run exists already"):
        RunStore(store, "old-run").write_shard(ShardKey(3, 0), df)
    run.write_shard(ShardKey(4, 0), df.assign(shard_id=4))
    assert run.shards() == [ShardKey(3, 0), ShardKey(4, 0)]


def test_labels_are_ingested_once_per_label_id(store):
    run = RunStore(store, "run-1")
    assert run.write_labels("a", _labels(["x", "y"])) is not None
    assert run.write_labels("b", _labels(["y", "z", "z"])) is not None  # y is known, z given twice
    assert run.write_labels("c", _labels(["x"])) is None  # nothing new: nothing written
    labels = run.read_labels()
    assert sorted(labels["label_id"]) == ["x", "y", "z"]
    s_i, s_j, g, y = labels_to_arrays(pd.concat([labels, _labels(["u"], answer="unknown")]))
    assert s_i.shape == (3, 2) and (y == 1).all()  # "unknown" carries no label


def test_bad_labels_and_names_are_refused_with_the_value(store):
    run = RunStore(store, "run-1")
    with pytest.raises(ValueError, match=r"label answers \['left'\] are not accepted"):
        run.write_labels("bad", _labels(["x"], answer="left"))
    with pytest.raises(ValueError, match="run id '../escape' is not accepted"):
        RunStore(store, "../escape")
    assert run.label_keys() == []


def test_an_s3_listing_pages_through_every_key(s3_endpoint):
    store = s3_store(s3_endpoint, list_page_size=2)
    keys = [f"runs/r/k{i}" for i in range(5)]
    for key in keys + ["runs/other/x"]:
        store.put_bytes(key, b"x")
    calls = []
    store.client.meta.events.register("before-call.s3.ListObjectsV2", lambda **kw: calls.append(kw["params"]))
    assert store.list("runs/r/") == keys
    assert len(calls) == 3 and all(c["query_string"]["max-keys"] == 2 for c in calls)  # 2 + 2 + 1 keys
    assert "continuation-token" in calls[1]["query_string"]
    with pytest.raises(ValueError, match="list_page_size must be an integer from 1 to 1000"):
        S3BlobStore(store.bucket, client=store.client, list_page_size=5000)


class _FlakyS3Handler(BaseHTTPRequestHandler):
    """An S3 endpoint that answers each request with the next status of the server's
    ``script`` (S3's error XML; "SlowDown" is a throttling 503), then 200 with a body."""

    protocol_version = "HTTP/1.1"
    codes = {500: "InternalError", 503: "ServiceUnavailable", "SlowDown": "SlowDown", 404: "NoSuchKey",
             403: "AccessDenied"}

    def log_message(self, format, *args) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802
        server = self.server
        with server.lock:
            server.requests += 1
            step = server.script.pop(0) if server.script else 200
        status = 503 if step == "SlowDown" else step
        body = b"stored bytes" if status == 200 else (
            f"<?xml version=\"1.0\" encoding=\"UTF-8\"?><Error><Code>{self.codes[step]}</Code>"
            f"<Message>failing on purpose</Message><RequestId>r{server.requests}</RequestId></Error>").encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/octet-stream" if status == 200 else "application/xml")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("x-amz-request-id", f"r{server.requests}")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_HEAD = do_GET


class _FlakyS3(BackgroundHTTPServer):
    handler = _FlakyS3Handler
    thread_name = "flaky-s3"

    def __init__(self) -> None:
        super().__init__("127.0.0.1", 0)

    def configure(self, httpd) -> None:
        httpd.lock, httpd.requests, httpd.script = threading.Lock(), 0, []

    def expect(self, script: list) -> None:
        self._httpd.requests, self._httpd.script = 0, list(script)

    @property
    def requests(self) -> int:
        return self._httpd.requests


@pytest.fixture()
def flaky_s3(monkeypatch):
    for var, value in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"),
                       ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(var, value)
    with _FlakyS3() as server:
        yield server


def test_s3_errors_are_retried_by_botocore_and_others_raised_at_once(flaky_s3):
    store = S3BlobStore("bucket", "gear", client=make_s3_client(flaky_s3.url, max_attempts=4))
    flaky_s3.expect([500, 503, "SlowDown"])  # transient, transient, throttled: the fourth try works
    assert store.get_bytes("runs/r/x.bin") == b"stored bytes" and flaky_s3.requests == 4
    flaky_s3.expect([500] * 10)
    with pytest.raises(botocore.exceptions.ClientError, match="InternalError.*reached max retries: 3"):
        store.get_bytes("runs/r/x.bin")
    assert flaky_s3.requests == 4  # max_attempts tries, the first included
    flaky_s3.expect([404, 404])
    assert store.exists("runs/r/missing.bin") is False and flaky_s3.requests == 1  # not retried
    flaky_s3.expect([403])
    with pytest.raises(botocore.exceptions.ClientError, match="403"):
        store.exists("runs/r/x.bin")
    assert flaky_s3.requests == 1
    with pytest.raises(ValueError, match="max_attempts must be an integer >= 1"):
        make_s3_client(flaky_s3.url, max_attempts=0)


def test_the_default_s3_store_tries_each_call_8_times(flaky_s3):
    store = open_store("s3://bucket/gear", endpoint_url=flaky_s3.url)
    assert store.client.meta.config.retries["mode"] == "standard" and S3_MAX_ATTEMPTS == 8
    assert (store.client.meta.config.connect_timeout, store.client.meta.config.read_timeout) == (5.0, 60.0)
    flaky_s3.expect([503] * 20)
    with pytest.raises(botocore.exceptions.ClientError, match="ServiceUnavailable"):
        store.get_bytes("runs/r/x.bin")
    assert flaky_s3.requests == 8
    dead = S3BlobStore("bucket", client=make_s3_client(f"http://127.0.0.1:{free_port()}", max_attempts=2))
    with pytest.raises(botocore.exceptions.EndpointConnectionError):  # nothing listens: retried, then raised
        dead.get_bytes("x")


def test_a_local_write_is_atomic(tmp_path):
    store = LocalBlobStore(tmp_path)
    store.put_bytes("runs/a/x.bin", b"1" * 1000)
    assert not [p for p in tmp_path.rglob(".tmp-*")]
    store.put_bytes("runs/a/x.bin", b"2")
    assert store.get_bytes("runs/a/x.bin") == b"2"
    assert store.list("runs/") == ["runs/a/x.bin"]


def test_open_store_rejects_what_it_cannot_use(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="cannot be created"):
        open_store(str(tmp_path / "file" / "sub"))
    with pytest.raises(ValueError, match="names no bucket"):
        open_store("s3:///prefix")


def test_the_buffer_reads_teleop_marks_and_shards_written_before_the_column(tmp_path):
    from tasks.buffer import load_buffer

    run = RunStore(LocalBlobStore(tmp_path), "run-1")
    rows = {"obs_0": np.arange(4.0), "next_obs_0": np.arange(1.0, 5.0), "action": np.arange(4)}
    run.write_shard(ShardKey(0), pd.DataFrame(rows | {"shard_id": 0, "teleop": [True, True, False, False]}))
    run.write_shard(ShardKey(1), pd.DataFrame(rows | {"shard_id": 1}))  # an older shard: no teleop column
    buf = load_buffer(run, 1)
    assert buf.teleop.tolist() == [True, True, False, False] + [False] * 4
    assert buf.stream_ids.tolist() == [0] * 4 + [1000] * 4  # round * 1000 + collector


def test_the_warm_start_demos_stay_in_the_buffer_when_their_shard_ages_out(tmp_path):
    from tasks.buffer import load_buffer

    run = RunStore(LocalBlobStore(tmp_path), "run-1")
    for i in range(3):
        n = 10
        run.write_shard(ShardKey(i), pd.DataFrame({"obs_0": np.arange(n) + 100.0 * i, "next_obs_0": np.arange(1, n + 1) + 100.0 * i,
                                         "action": np.full(n, i), "shard_id": i,
                                         "teleop": [i == 0 and k < 4 for k in range(n)]}))
    buf = load_buffer(run, 1, max_rows=15, keep_demos=True)  # shards 2 and half of 1: shard 0 aged out
    assert buf.teleop.tolist() == [True] * 4 + [False] * 15
    assert buf.stream_ids.tolist() == [-1000] * 4 + [1000] * 5 + [2000] * 10  # the demos are a stream of their own
    assert buf.states[:4, 0].tolist() == [0.0, 1.0, 2.0, 3.0]
    whole = load_buffer(run, 1, max_rows=100, keep_demos=True)  # nothing aged out: nothing added
    assert len(whole) == 30 and whole.teleop.sum() == 4 and (whole.stream_ids >= 0).all()
    part = load_buffer(run, 1, max_rows=25, keep_demos=True)  # the demo half of shard 0 aged out, its rest kept
    assert part.teleop.sum() == 4 and len(part) == 29 and part.stream_ids[:4].tolist() == [-1000] * 4


def test_a_checkpoint_loads_with_the_layout_it_was_written_with(tmp_path):
    import io

    import torch

    from gear_core.config import NetworkConfig, PolicyConfig
    from gear_core.policy import GoalPolicy
    from infra.checkpoints import policy_from_bytes, policy_to_bytes
    from envs import env_spec

    spec = env_spec("pusher")
    cfg = PolicyConfig(network=NetworkConfig(hidden=(8,), fourier_scale=2))
    old = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, 0)  # all four goal dims, as before goal_dims
    loaded, _ = policy_from_bytes(policy_to_bytes(old, None, "pusher", cfg, 0))
    assert loaded.model.layout == {"periodic_dims": (), "goal_dims": ()}
    s, g = np.zeros((3, 4)), np.ones((3, 4))
    assert torch.equal(loaded.logits(torch.tensor(s, dtype=torch.float32), torch.tensor(g, dtype=torch.float32)),
                       old.logits(torch.tensor(s, dtype=torch.float32), torch.tensor(g, dtype=torch.float32)))
    ck = torch.load(io.BytesIO(policy_to_bytes(old, None, "pusher", cfg, 0)), weights_only=True)
    for k in ("periodic_dims", "goal_dims"):  # a checkpoint from before the layout was stored
        del ck["network"][k]
    buf = io.BytesIO()
    torch.save(ck, buf)
    with pytest.raises(ValueError, match="a policy checkpoint of env 'pusher' does not fit the network"):
        policy_from_bytes(buf.getvalue())


def test_streams_never_cross_collectors_and_relabelled_goals_stay_in_them(tmp_path):
    """Two collectors' shards of the same rounds: every stream is one (round, collector),
    and every hindsight pair (t1, t2) lies inside one stream with t2 >= t1."""
    from gear_core.relabel import hindsight_indices, stream_ends
    from tasks.buffer import STREAM_STRIDE, load_buffer

    run = RunStore(LocalBlobStore(tmp_path), "run-2c")
    for r in range(3):
        for c in range(2):
            n = 7 + r + 3 * c
            run.write_shard(ShardKey(r, c), pd.DataFrame({
                "obs_0": np.arange(n) + 1000.0 * c + 100.0 * r, "next_obs_0": np.arange(1, n + 1) + 1000.0 * c + 100.0 * r,
                "action": np.full(n, c), "shard_id": r, "collector": c}))
    buf = load_buffer(run, 1)
    collector = buf.stream_ids % STREAM_STRIDE
    assert (collector == (buf.states[:, 0] >= 1000)).all()  # each row's stream names its own collector
    assert len(np.unique(buf.stream_ids)) == 6
    ends = stream_ends(buf.stream_ids)
    t1, t2 = hindsight_indices(ends, 50, 5000, np.random.default_rng(0))
    assert (t2 >= t1).all() and (buf.stream_ids[t1] == buf.stream_ids[t2]).all()
    assert (buf.next_states[t2, 0] > buf.states[t1, 0]).all()  # the goal lies after its step, on the same robot
    assert ((buf.states[t1, 0] >= 1000) == (buf.next_states[t2, 0] >= 1000)).all()
