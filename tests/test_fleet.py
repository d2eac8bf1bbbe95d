"""Several collectors feeding one learner, on Prefect's threads and on a real Dask
LocalCluster (2 worker processes), tracked through a real MLflow tracking server."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flows.gear_flow import gear_run_flow
from flows.task_runners import make_task_runner
from infra.blob_store import LocalBlobStore
from infra.checkpoints import policy_from_bytes
from infra.shards import RunStore, ShardKey
from infra.tracking import client_for, download_bytes
from infra.tracking_server import local_tracking_server
from tests.s3_server import free_port
from tests.test_flow import _overrides

FIXTURE = Path(__file__).parent / "fixtures" / "old_layout_run"
STEPS = 1600  # 2 collectors: warm start 2 x 400, then round 1 of 2 x 400


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """``mlflow server`` on 127.0.0.1 over a SQLite store, as a lab would run it for
    several workers; stopped after the module."""
    root = tmp_path_factory.mktemp("mlflow-server")
    with local_tracking_server(f"sqlite:///{root / 'mlflow.db'}", (root / "artifacts").as_uri()) as uri:
        yield uri


def _run(data_dir, run_id, task_runner, tracking_uri=None):
    runner = make_task_runner(task_runner, dask_workers=2 if task_runner == "dask" else None)
    return gear_run_flow.with_options(task_runner=runner)(
        steps=STEPS, seed=4, data_dir=str(data_dir), run_id=run_id, overrides=_overrides(), collectors=2,
        tracking_uri=tracking_uri)


@pytest.fixture(scope="module")
def fleet_runs(prefect_harness, tmp_path_factory, mlflow_server):
    """The same 2-collector run twice: on threads, and on Dask with the MLflow server,
    where the first ``collect`` to reach its shard write kills its worker process."""
    threads_dir = tmp_path_factory.mktemp("threads")
    threads = _run(threads_dir, "fleet", "threads")
    dask_dir = tmp_path_factory.mktemp("dask")
    crash_dir = tmp_path_factory.mktemp("crash-markers")
    os.environ.update(GEAR_CRASH_AT="collect.before_shard", GEAR_CRASH_ONCE_DIR=str(crash_dir))
    try:  # the LocalCluster's worker processes inherit the crash point
        dask = _run(dask_dir, "fleet", "dask", tracking_uri=mlflow_server)
    finally:
        del os.environ["GEAR_CRASH_AT"], os.environ["GEAR_CRASH_ONCE_DIR"]
    return {"threads": (threads_dir, threads), "dask": (dask_dir, dask), "crash_dir": crash_dir}


def _shards(data_dir) -> dict[ShardKey, pd.DataFrame]:
    run = RunStore(LocalBlobStore(data_dir), "fleet")
    return {k: run.read_shard(k) for k in run.shards()}


def test_every_round_has_a_shard_of_each_collector(fleet_runs):
    for name in ("threads", "dask"):
        data_dir, summary = fleet_runs[name]
        assert sorted(_shards(data_dir)) == [ShardKey(r, c) for r in range(2) for c in range(2)], name
        files = os.listdir(Path(data_dir) / "runs/fleet/trajectories")
        assert len(files) == 4 and not [f for f in files if f.startswith(".tmp-")], files
        assert summary["env_steps"] == STEPS


def test_each_robot_resumes_where_its_own_last_shard_ended(fleet_runs):
    shards = _shards(fleet_runs["dask"][0])
    for c in range(2):
        for r in (1,):
            prev, nxt = shards[ShardKey(r - 1, c)], shards[ShardKey(r, c)]
            assert (nxt["collector"] == c).all() and (nxt["policy_round"] == r - 1).all()
            assert nxt["episode"].iloc[0] == prev["episode"].iloc[-1] + 1  # its own episode counter
            assert nxt["direction"].iloc[0] == 1 - prev["direction"].iloc[-1]
            end = prev[["next_obs_0", "next_obs_1"]].iloc[-1].to_numpy()
            other = shards[ShardKey(r - 1, 1 - c)][["next_obs_0", "next_obs_1"]].iloc[-1].to_numpy()
            start = nxt[["obs_0", "obs_1"]].iloc[0].to_numpy()
            assert np.linalg.norm(start - end) <= 0.0708 < np.linalg.norm(end - other)
    # two robots, two seeds: their warm starts differ
    assert not np.allclose(shards[ShardKey(0, 0)]["obs_0"].to_numpy()[:50], shards[ShardKey(0, 1)]["obs_0"].to_numpy()[:50])


def test_the_same_seed_gives_the_same_shards_on_threads_and_on_dask(fleet_runs):
    a, b = _shards(fleet_runs["threads"][0]), _shards(fleet_runs["dask"][0])
    assert sorted(a) == sorted(b)
    for key in a:
        pd.testing.assert_frame_equal(a[key], b[key], obj=str(key))


def test_a_worker_killed_during_collect_is_replaced_and_nothing_is_lost_or_doubled(fleet_runs):
    """The kill happened (its marker is there), the collect was retried on a live
    worker, and the run's shards equal the uninterrupted run's (above), once each."""
    assert (fleet_runs["crash_dir"] / "collect.before_shard.crashed").exists()
    data_dir, summary = fleet_runs["dask"]
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"


def test_the_dask_run_logs_every_metric_through_the_tracking_server(fleet_runs, mlflow_server):
    (threads_dir, threads), (dask_dir, dask) = fleet_runs["threads"], fleet_runs["dask"]
    assert dask["tracking_uri"] == mlflow_server
    remote, local = client_for(mlflow_server), client_for(threads["tracking_uri"])
    r_run, l_run = remote.get_run(dask["mlflow_run_id"]), local.get_run(threads["mlflow_run_id"])
    assert set(r_run.data.metrics) == set(l_run.data.metrics)
    for key in r_run.data.metrics:  # every key at every step, once, as on the single-process store
        r_steps = sorted(m.step for m in remote.get_metric_history(r_run.info.run_id, key))
        l_steps = sorted(m.step for m in local.get_metric_history(l_run.info.run_id, key))
        assert r_steps == l_steps, key
    assert sorted(m.step for m in remote.get_metric_history(r_run.info.run_id, "env_steps")) == [800, 1600]
    success = remote.get_metric_history(r_run.info.run_id, "eval_success_rate")
    assert [m.step for m in success] == [800, 1600] and all(0 <= m.value <= 1 for m in success)
    assert r_run.data.params["collectors"] == "2"
    policy, _ = policy_from_bytes(download_bytes(mlflow_server, r_run.info.run_id, "checkpoints/policy-000001.pt"))
    a = policy.act(np.array([[0.4, -0.4]]), np.array([[0.25, 0.25]]), np.random.default_rng(0))
    assert a.shape == (1,) and 0 <= a[0] < 9


def test_a_run_stored_before_collectors_resumes_exactly_as_the_old_code_continued_it(prefect_harness, tmp_path,
                                                                                      monkeypatch):
    # the old code's Four Rooms had gaps where walls meet the arena's edge (gear/FourRooms-v0)
    import envs
    from envs.four_rooms import FourRoomsEnv

    envs._load_builtin()
    monkeypatch.setitem(envs._REGISTRY, "four_rooms", lambda: FourRoomsEnv(edge_gaps=True))
    shutil.copytree(FIXTURE / "runs", tmp_path / "runs")
    state_path = tmp_path / "runs/old-layout/run.json"
    state = json.loads(state_path.read_text())
    assert "collectors" not in state["config"]
    tracking_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"  # the fixture keeps no MLflow store: a fresh run stands in
    client = client_for(tracking_uri)
    state["mlflow_run_id"] = client.create_run(client.create_experiment("gear-four_rooms")).info.run_id
    state["tracking_uri"] = tracking_uri
    state_path.write_text(json.dumps(state))
    stored = {k: v for k, v in _overrides().items() if k != "eval_video_frames"}  # the old run has the default
    summary = gear_run_flow(steps=1600, seed=5, data_dir=str(tmp_path), run_id="old-layout", overrides=stored)
    assert summary["env_steps"] == 1600 and summary["mlflow_run_id"] == state["mlflow_run_id"]
    run = RunStore(LocalBlobStore(tmp_path), "old-layout")
    assert run.shards() == [ShardKey(r, 0) for r in range(4)]
    for r in (2, 3):
        new = run.read_shard(ShardKey(r, 0))
        old = pd.read_parquet(FIXTURE / f"continued/shard-{r:06d}.parquet")
        assert (new["policy_round"] == r - 1).all()
        pd.testing.assert_frame_equal(new.drop(columns=["collector", "policy_round"]), old)
    from infra.checkpoints import density_from_bytes

    _, counted = density_from_bytes(run.store.get_bytes(run.checkpoint_key("density", 3)))
    assert counted == [ShardKey(r, 0) for r in range(4)]  # the legacy shards were counted once, as collector 0's


def test_bad_fleet_options_stop_before_any_work(prefect_harness, tmp_path, capsys):
    from flows.cli import main as cli_main

    data_dir = tmp_path / "data"
    with pytest.raises(SystemExit):
        cli_main(["run", "--collectors", "0", "--data-dir", str(data_dir)])
    assert "--collectors 0 is not accepted: give at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["run", "--task-runner", "ray-on-mars", "--data-dir", str(data_dir)])
    assert "invalid choice: 'ray-on-mars'" in capsys.readouterr().err
    dead = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.time()
    assert cli_main(["run", "--task-runner", "dask", "--dask-address", dead, "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err
    assert f"no Dask scheduler answers at --dask-address '{dead}'" in err and time.time() - t0 < 30
    assert cli_main(["run", "--dask-address", dead, "--data-dir", str(data_dir)]) == 2
    assert "--dask-address and --dask-workers need --task-runner dask" in capsys.readouterr().err
    assert cli_main(["run", "--set", "collectors=1000", "--data-dir", str(data_dir)]) == 2
    assert "collectors must be an integer from 1 to 999, got 1000" in capsys.readouterr().err
    assert not data_dir.exists()  # nothing was created


def test_a_run_uses_an_existing_cluster_given_by_address(prefect_harness, tmp_path):
    """`dask scheduler` + `dask worker` started as the README says; the run's tasks run
    in that worker process (it has read the run's shards)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    bin_dir = Path(sys.executable).parent
    log = open(tmp_path / "dask.log", "wb")
    procs = [subprocess.Popen([str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard", "--preload", "flows.gear_flow"], stdout=log, stderr=log,
                              start_new_session=True)]
    try:
        procs.append(subprocess.Popen([str(bin_dir / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard", "--host", "127.0.0.1", "--preload", "flows.gear_flow"],
                                      stdout=log, stderr=log, start_new_session=True,
                                      env=dict(os.environ, GEAR_TORCH_THREADS="1")))
        from distributed import Client

        with Client(address, timeout="180s") as client:  # both import gear first (--preload): slow on a busy machine
            client.wait_for_workers(1, timeout=180)
            runner = make_task_runner("dask", dask_address=address)
            summary = gear_run_flow.with_options(task_runner=runner)(
                steps=800, seed=6, data_dir=str(tmp_path / "data"), run_id="on-cluster", overrides=_overrides())
            cached = client.run(lambda: sorted(k for _, k in __import__("infra.shards").shards.SHARD_CACHE._items))
        run = RunStore(LocalBlobStore(tmp_path / "data"), "on-cluster")
        assert run.shards() == [ShardKey(0, 0), ShardKey(1, 0)] and summary["env_steps"] == 800
        (worker_keys,) = cached.values()
        assert [k for k in worker_keys if "/trajectories/" in k] == [run.shard_key(k) for k in run.shards()]
    finally:
        for proc in reversed(procs):
            os.killpg(proc.pid, 15)
            proc.wait(timeout=30)
