"""A local MLflow tracking server, the single writer of a SQLite store.

Several processes (Dask workers, several runs at once) logging straight into one SQLite
file lock it; ``mlflow server`` in front of the file serialises the writes, and every
process logs over HTTP instead. The server listens on 127.0.0.1 by default.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Iterator
from urllib.parse import urlparse

START_TIMEOUT_S = 120.0  # a cold start on a busy 2-core machine took 55-95 s


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on at ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def server_log_path(backend_store_uri: str, port: int) -> Path:
    """Where the server's stderr goes: beside the SQLite file, or in the temp folder for
    any other backend store."""
    if backend_store_uri.startswith("sqlite:///"):
        return Path(backend_store_uri[len("sqlite:///"):]).parent / "mlflow-server.log"
    return Path(tempfile.gettempdir()) / f"mlflow-server-{port}.log"


def _as_uri(location: str) -> str:
    """A URI for an artifact location given as a URI or as a local path."""
    if not urlparse(location).scheme:
        return Path(location).expanduser().resolve().as_uri()
    return location


def _log_tail(path: Path, n_chars: int = 3000) -> str:
    try:
        return path.read_text(errors="replace")[-n_chars:]
    except OSError:
        return "(no log)"


def _stop(proc: subprocess.Popen) -> None:
    """Stops the server's whole process group (uvicorn and its workers) and waits."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


@contextlib.contextmanager
def local_tracking_server(backend_store_uri: str, artifacts_destination: str, host: str = "127.0.0.1",
                          timeout_s: float = START_TIMEOUT_S) -> Iterator[str]:
    """Runs ``mlflow server`` over ``backend_store_uri`` (artifacts proxied to
    ``artifacts_destination``, a URI or a folder) on a free port of ``host`` and yields
    its URI (``http://127.0.0.1:PORT``) once ``GET /health`` answers; stops it (its
    whole process group) on exit. Raises RuntimeError with the tail of the server's log
    when it exits or does not answer within ``timeout_s``."""
    if backend_store_uri.startswith("sqlite:///"):
        Path(backend_store_uri[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    port = free_port(host)
    log_path = server_log_path(backend_store_uri, port)
    command = [sys.executable, "-m", "mlflow", "server", "--host", host, "--port", str(port),
               "--backend-store-uri", backend_store_uri, "--artifacts-destination", _as_uri(artifacts_destination),
               "--workers", "1"]
    # no job runner (MLflow's GenAI jobs): a second heavy process to start, and unused here
    env = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **os.environ}
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, env=env, start_new_session=True)
    uri = f"http://{host}:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2):
                    break
            except OSError:
                if proc.poll() is not None:
                    raise RuntimeError(f"mlflow server over {backend_store_uri} exited with code {proc.returncode} "
                                       f"before answering; the end of {log_path}:\n{_log_tail(log_path)}") from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"mlflow server over {backend_store_uri} did not answer {uri}/health within "
                                       f"{timeout_s:.0f} s; the end of {log_path}:\n{_log_tail(log_path)}") from None
                time.sleep(0.3)
        yield uri
    finally:
        _stop(proc)
