"""Kept for tests/test_fleet.py, which imports ``free_port`` from here: the S3 server
helpers live in gear_testing.s3_server (remove this file once test_fleet imports that)."""

from gear_testing.s3_server import free_port  # noqa: F401
