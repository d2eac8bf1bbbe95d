"""Killed at every boundary of a round, resumed, and equal to the run left alone.

One short Four Rooms run (2 rounds, oracle labels, the GEAR method: every task of the
DAG) is killed by SIGKILL at each named crash point in turn (``infra.crash_points``:
each point fires once, so the run is killed once per point, 19 times), each time
resumed by a fresh process from what storage and MLflow hold; then it must equal an
uninterrupted run of the same seed: the same shards, checkpoints, requests and labels,
every MLflow metric at every step exactly once with the same values, one FINISHED
MLflow run. The processes are forked from one driver (``tests/crash_runner.py``) so
that 20 starts cost 20 runs, not 20 interpreter start-ups.
"""

import json
import os
import shlex
import subprocess
import sys

import pytest

from infra.crash_points import CRASH_POINTS
from infra.run_diff import diff_runs, mlflow_runs

RUN = ["run", "--env", "four_rooms", "--steps", "400", "--seed", "5", "--run-id", "crashy",
       "--set", "warmup_steps=200", "--set", "round_steps=200", "--set", "labels_per_round=10",
       "--set", "eval_every_rounds=2", "--set", "eval_episodes=2", "--set", "policy.updates_per_round=20",
       "--set", "proximity.steps=20", "--set", "exploration.n_candidates=50", "--set", "eval_video_frames=4"]


@pytest.fixture(scope="module")
def crashed(prefect_harness, tmp_path_factory):
    from prefect.settings import PREFECT_API_URL

    root = tmp_path_factory.mktemp("crash")
    ref, crashed_dir = root / "reference", root / "crashed"
    env = dict(os.environ, PREFECT_API_URL=PREFECT_API_URL.value())  # the session's Prefect server
    out = root / "result.json"
    cmd = [sys.executable, "-m", "tests.crash_runner", "--out", str(out), "--once-dir", str(root / "once"),
           "--points", ",".join(CRASH_POINTS), "--reference-args", shlex.join(RUN + ["--data-dir", str(ref)]),
           "--", *RUN, "--data-dir", str(crashed_dir)]
    with open(root / "log.txt", "w") as log:
        subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, timeout=900, check=True,
                       cwd=os.path.dirname(os.path.dirname(__file__)))
    return {"ref": str(ref), "crashed": str(crashed_dir), "result": json.loads(out.read_text()),
            "log": (root / "log.txt").read_text()}


def test_the_run_is_killed_once_at_every_point_and_finishes(crashed):
    attempts = crashed["result"]["attempts"]
    assert crashed["result"]["reference"]["exit"] == 0, crashed["log"][-3000:]
    fired = [p for a in attempts for p in a["fired"]]
    assert sorted(fired) == sorted(CRASH_POINTS), (fired, crashed["log"][-3000:])
    assert [a["exit"] for a in attempts] == [-9] * len(CRASH_POINTS) + [0], crashed["log"][-3000:]
    assert crashed["result"]["preimported"] > 100  # what the reference run imported lazily, imported before the forks


def test_the_resumed_run_equals_the_run_left_alone(crashed):
    diff = diff_runs(crashed["ref"], crashed["crashed"], "crashy")
    assert diff.same, str(diff)
    assert diff.files_compared >= 2 * 3 + 2  # shards, checkpoints of three kinds a round, requests
    assert diff.metric_points > 60


def test_one_finished_mlflow_run_and_a_store_that_is_not_half_made(crashed):
    from infra.blob_store import open_store
    from infra.shards import RunStore

    state = RunStore(open_store(crashed["crashed"]), "crashy").read_state()
    runs = mlflow_runs(state["tracking_uri"], "crashy")
    assert [r.info.status for r in runs] == ["FINISHED"]
    assert runs[0].info.run_id == state["mlflow_run_id"]
    assert state["completed_rounds"] == 1
    leftovers = [n for n in os.listdir(crashed["crashed"]) if ".building-" in n or "half-made" in n]
    assert leftovers == []
