"""Test-session set-up: quiet, CPU-only, and one Prefect test harness for the session."""

import os

from flows.cli import set_quiet_defaults

# one torch thread a test process: `make test` runs two test processes side by side
# (pytest-xdist) on this 2-core machine, and two OpenMP threads of each on busy cores
# wait on each other (a proximity fit took 59 s instead of 2 s)
os.environ.setdefault("GEAR_TORCH_THREADS", "1")
set_quiet_defaults()
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def prefect_harness():
    """A temporary Prefect server (SQLite) for the whole test session."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def s3_endpoint():
    """moto's S3 server on 127.0.0.1 for the whole session; tests make their own buckets."""
    from gear_testing.s3_server import moto_s3_server

    with moto_s3_server() as url:
        yield url
