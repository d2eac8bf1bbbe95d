"""Test doubles for the GEAR pipeline: what tests, benchmarks and offline demos run in
place of AWS and of people.

* ``gear_testing.mturk_server``: a local server speaking MTurk's requester API (the
  unchanged boto3 ``mturk`` client works against it) and ``mturk_client`` for it;
* ``gear_testing.simulated_workers``: careful, noisy, spamming and quitting workers
  that answer its HITs;
* ``gear_testing.s3_server``: moto's S3 server on 127.0.0.1 and fresh buckets on it.

Production code (flows, tasks, gear_core, envs, infra) never imports this package
(tests/test_import_rules.py checks it).
"""

FAKE_KEY_ID = "testing"  # credentials for the local servers only: they check a request is signed, not by whom
FAKE_SECRET = "testing"
