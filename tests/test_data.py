"""The stored data describes itself and can be queried whole: env facts on the specs,
Parquet schema metadata on every shard and label file, one dataset over all runs of all
envs (``infra.datasets``, ``gear data``), evaluation rollouts stored as their own shards,
and a self-contained run.json."""

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.dataset as pds
import pyarrow.parquet as pq
import pytest

from envs import available_envs, env_spec, make_env
from envs.base import EnvSpec
from infra.blob_store import LocalBlobStore
from infra.datasets import trajectories
from infra.provenance import _code_version, _git_state, code_version
from infra.shards import RunStore, ShardKey, file_metadata
from tasks.buffer import shard_frame

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "fixtures" / "old_layout_run"


# ---- 1. env facts ------------------------------------------------------------------------

def test_every_env_names_its_state_dims_units_actions_and_directions():
    for name in available_envs():
        spec = env_spec(name)
        assert len(spec.state_names) == len(spec.state_units) == spec.state_dim, name
        assert all(spec.state_units) and len(set(spec.state_names)) == spec.state_dim, name
        assert len(spec.action_meanings) == len(spec.action_names) == spec.n_actions, name
        assert [m.split(":")[0] for m in spec.action_meanings] == list(spec.action_names), name
        assert len(spec.direction_meanings) == 2, name
        facts = spec.facts()
        assert json.loads(json.dumps(facts)) == facts  # plain JSON
        assert facts["direction_meanings"].keys() == {"0", "1"}
    assert env_spec("locobot").state_names == ("x", "y", "theta") and env_spec("locobot").state_units[2] == "pi rad"
    assert env_spec("four_rooms").action_meanings[1] == "E: move x +0.05 (east)"
    assert env_spec("pusher").state_names[2:] == ("puck_x", "puck_y") and env_spec("pusher").state_units == ("m",) * 4
    if "kitchen" in available_envs():
        assert env_spec("kitchen").state_units == ("m", "m", "m", "rad")


def test_the_action_meanings_say_what_the_env_does():
    env = make_env("four_rooms")
    start = np.array([0.3, -0.3])  # the middle of the bottom-right room: no wall within a step
    for a, meaning in enumerate(env.spec_.action_meanings):
        env.reset(options={"state": start})
        moved = env.step(a)[0]["observation"] - start
        said = dict.fromkeys("xy", 0.0) | {ax: float(v) for ax, v in re.findall(r"([xy]) ([+-][0-9.]+)", meaning)}
        assert np.allclose(moved, [said["x"], said["y"]], atol=1e-12), meaning
    locobot = make_env("locobot")
    for theta, after_forward in ((0.0, [2.25, -1.0]), (0.5, [2.0, -0.75]), (1.0, [1.75, -1.0])):  # +x, +y, -x
        locobot.reset(options={"state": np.array([2.0, -1.0, theta])})  # the start: open floor around it
        assert np.allclose(locobot.step(2)[0]["observation"], [*after_forward, theta])  # forward 0.25 m
    locobot.reset(options={"state": np.array([2.0, -1.0, 0.0])})
    assert np.allclose(locobot.step(0)[0]["observation"], [2.0, -1.0, -1 / 6])  # rotate_cw: theta -1/6 (30 deg)
    assert np.allclose(locobot.step(1)[0]["observation"], [2.0, -1.0, 0.0])  # rotate_ccw: back


def test_an_env_spec_with_the_wrong_number_of_names_is_refused():
    base = env_spec("four_rooms")
    fields = {f: getattr(base, f) for f in base.__dataclass_fields__}
    with pytest.raises(ValueError, match=r"EnvSpec 'four_rooms': state_units has 3 entries, accepted: 2 \(or none\)"):
        EnvSpec(**fields | {"state_units": ("m", "m", "m")})
    with pytest.raises(ValueError, match=r"action_meanings has 1 entries, accepted: 9"):
        EnvSpec(**fields | {"action_meanings": ("noop: no move",)})


# ---- code version -----------------------------------------------------------------------

def test_code_version_names_this_checkout_once_per_process(tmp_path, monkeypatch):
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    found = code_version()
    from importlib.metadata import version

    assert found["package_version"] == version("gear-pipeline") and found["git_commit"] == head
    assert isinstance(found["git_dirty"], bool)
    found["git_commit"] = "changed by a caller"
    hits = _code_version.cache_info().hits
    assert code_version()["git_commit"] == head and _code_version.cache_info().hits == hits + 1  # no second git call
    assert _git_state(tmp_path) == (None, None)  # not a checkout
    monkeypatch.setenv("PATH", str(tmp_path))  # no git at all
    assert _git_state(ROOT) == (None, None)


# ---- 2. schema metadata ------------------------------------------------------------------

def _steps(n: int, d: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"episode": np.zeros(n, np.int64), "step": np.arange(n, dtype=np.int64), "state": rng.normal(size=(n, d)),
            "next_state": rng.normal(size=(n, d)), "goal": rng.normal(size=(n, d)), "subgoal": rng.normal(size=(n, d)),
            "action": rng.integers(0, 4, n), "direction": np.arange(n) % 2, "random": np.zeros(n, bool),
            "teleop": np.zeros(n, bool), "oracle_distance": rng.uniform(size=n), "success": np.zeros(n, bool)}


def _tiny_run(store, run_id: str, env: str, rows_per_round: list[int], collector: int = 0) -> dict[ShardKey, pd.DataFrame]:
    """A run whose run.json names ``env`` (as an older run.json does: config only) and
    one shard a round, built by the collector's own frame builder."""
    run = RunStore(store, run_id)
    run.write_state({"config": {"env": env}, "mlflow_run_id": "none"})
    d = env_spec(env).state_dim
    written = {}
    for r, n in enumerate(rows_per_round):
        key = ShardKey(r, collector)
        written[key] = shard_frame(run_id, key, _steps(n, d, seed=r), d, policy_round=r - 1)
        run.write_shard(key, written[key])
    return written


def test_shards_and_label_files_carry_the_env_the_columns_and_the_code_version(tmp_path):
    store = LocalBlobStore(tmp_path)
    _tiny_run(store, "lb", "locobot", [5], collector=2)
    meta = file_metadata(store.get_bytes("runs/lb/trajectories/shard-000000-c002.parquet"))
    assert meta["format"] == "gear/1" and meta["kind"] == "trajectories" and meta["run_id"] == "lb"
    assert meta["env"] == "locobot" and meta["env_spec"] == env_spec("locobot").facts()
    assert (meta["round"], meta["collector"]) == (0, 2)
    assert meta["code_version"] == code_version()
    assert meta["columns"]["obs_2"] == "state before the action: theta (pi rad)"
    assert meta["columns"]["next_obs_0"] == "state after the action: x (m)"
    assert meta["columns"]["direction"].startswith("0: towards the task goal, 1: back towards the initial state")
    assert set(meta["columns"]) == set(RunStore(store, "lb").read_shard(ShardKey(0, 2)).columns)

    run = RunStore(store, "lb")
    labels = pd.DataFrame({"label_id": ["a"], "run_id": ["lb"], "request_id": ["r0"], "pair_id": ["p0"],
                           "s_i": [[0.0, 0.0, 0.0]], "s_j": [[1.0, 1.0, 0.5]], "goal": [[-2.25, 1.25, 0.5]],
                           "answer": ["j"], "source": ["web"], "annotator": ["ann"], "hit_id": [""],
                           "assignment_id": [""], "created_at": [pd.Timestamp("2026-01-01", tz="UTC")]})
    key = run.write_labels("web-1", labels)
    meta = file_metadata(store.get_bytes(key))
    assert meta["kind"] == "labels" and meta["env"] == "locobot" and meta["name"] == "web-1"
    assert meta["env_spec"]["state_names"] == ["x", "y", "theta"]
    assert meta["columns"]["answer"].startswith("i: s_i is closer to the goal")
    assert len(run.read_labels()) == 1


def test_files_written_before_the_metadata_still_read(tmp_path):
    shutil.copytree(FIXTURE / "runs", tmp_path / "runs")
    run = RunStore(LocalBlobStore(tmp_path), "old-layout")
    old = tmp_path / "runs/old-layout/trajectories/shard-000000.parquet"
    assert file_metadata(old.read_bytes()) is None
    assert [len(run.read_shard(k)) for k in run.shards()] == [len(pd.read_parquet(p)) for p in
                                                              sorted((tmp_path / "runs/old-layout/trajectories").iterdir())]
    assert len(run.read_labels()) == 80
    # a shard this code adds to the old run is described; its run.json (config only) names the env
    run.write_shard(ShardKey(2, 0), run.read_shard(ShardKey(1, 0)).assign(shard_id=2))
    assert file_metadata(run.store.get_bytes(run.shard_key(ShardKey(2, 0))))["env"] == "four_rooms"


# ---- 3. every run of every env at once ---------------------------------------------------

def _two_envs(data_dir: Path) -> tuple[dict, dict]:
    store = LocalBlobStore(data_dir)
    return _tiny_run(store, "fr-run", "four_rooms", [7, 4]), _tiny_run(store, "lb-run", "locobot", [5, 3, 2])


def test_shards_of_two_envs_scan_together_without_losing_a_column(tmp_path):
    fr, lb = _two_envs(tmp_path)
    files = sorted(str(p) for p in tmp_path.rglob("*.parquet"))
    assert "obs_2" not in pds.dataset(files).schema.names  # the plain scan: the first file's schema wins

    data = trajectories(str(tmp_path))
    fr_cols, lb_cols = set(next(iter(fr.values())).columns), set(next(iter(lb.values())).columns)
    assert set(data.schema.names) == fr_cols | lb_cols | {"env"} and data.schema.names[:2] == ["run_id", "env"]
    assert data.count_rows() == 7 + 4 + 5 + 3 + 2
    table = data.to_table().to_pandas()
    assert table.groupby("run_id").size().to_dict() == {"fr-run": 11, "lb-run": 10}
    assert table.groupby("env").size().to_dict() == {"four_rooms": 11, "locobot": 10}
    locobot = table[table["env"] == "locobot"].sort_values(["shard_id", "row"])
    np.testing.assert_array_equal(locobot["obs_2"].to_numpy(), np.concatenate([df["obs_2"] for df in lb.values()]))
    np.testing.assert_array_equal(locobot["next_obs_2"].to_numpy(), np.concatenate([df["next_obs_2"] for df in lb.values()]))
    assert table.loc[table["env"] == "four_rooms", ["obs_2", "next_obs_2", "goal_2", "subgoal_2"]].isna().all().all()
    assert table.loc[table["env"] == "four_rooms", "obs_1"].notna().all()
    # a filter on env skips the other env's files without opening them
    assert len(list(data.get_fragments(filter=pds.field("env") == "locobot"))) == 3
    assert data.count_rows(filter=pds.field("env") == "locobot") == 10
    only = trajectories(str(tmp_path), env="four_rooms")
    assert only.count_rows() == 11 and json.loads(only.schema.metadata[b"gear"])["runs"] == {"fr-run": "four_rooms"}
    facts = json.loads(data.schema.metadata[b"gear"])["env_spec"]
    assert facts["locobot"]["state_units"] == ["m", "m", "pi rad"] and facts["four_rooms"]["state_dim"] == 2


def test_old_shards_join_the_scan_with_nulls_for_the_columns_they_lack(tmp_path):
    _two_envs(tmp_path)
    shutil.copytree(FIXTURE / "runs", tmp_path / "runs", dirs_exist_ok=True)
    data = trajectories(str(tmp_path))
    table = data.to_table(columns=["run_id", "env", "collector", "policy_round", "obs_1"]).to_pandas()
    old = table[table["run_id"] == "old-layout"]
    assert len(old) == 601 and (old["env"] == "four_rooms").all()
    assert old["collector"].isna().all() and old["policy_round"].isna().all() and old["obs_1"].notna().all()
    assert table.loc[table["run_id"] != "old-layout", "collector"].notna().all()


def test_gear_data_prints_the_runs_and_writes_one_file_of_everything(tmp_path, capsys):
    from flows.cli import main as cli_main

    _two_envs(tmp_path / "data")
    out = tmp_path / "all.parquet"
    assert cli_main(["data", "--data-dir", str(tmp_path / "data"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == "trajectories: 2 run(s), 2 env(s) (four_rooms, locobot), 21 rows, 26 columns"
    assert printed[1].split() == ["fr-run", "four_rooms", "2", "files", "11", "rows"]
    assert printed[2].split() == ["lb-run", "locobot", "3", "files", "10", "rows"]
    assert printed[-1] == f"wrote 21 rows to {out}"
    combined = pq.read_table(out)
    assert combined.num_rows == 21 and "obs_2" in combined.schema.names
    assert combined.column("obs_2").null_count == 11
    assert cli_main(["data", "--data-dir", str(tmp_path / "data"), "--env", "kitchen"]) == 2
    assert capsys.readouterr().err.strip() == (f"gear: error: env 'kitchen': no run of it has trajectories under "
                                               f"{tmp_path / 'data'}; envs stored: four_rooms, locobot")
    assert cli_main(["data", "--data-dir", str(tmp_path / "data"), "--kind", "evaluations"]) == 2
    assert "no evaluations files under" in capsys.readouterr().err


def test_the_readme_snippet_runs_as_written(tmp_path, monkeypatch):
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Querying the data", 1)[1].split("\n## ", 1)[0]
    snippet = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    _two_envs(tmp_path / "gear-data")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(snippet, "README.md", "exec"), scope)  # noqa: S102  (the README's own code)
    assert len(scope["locobot"]) == 10 and scope["locobot"]["obs_2"].notna().all()
    assert scope["everything"].num_rows == 21


def test_an_s3_data_dir_scans_the_same_way(s3_endpoint, monkeypatch):
    from gear_testing.s3_server import s3_store

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    store = s3_store(s3_endpoint)
    _tiny_run(store, "fr-run", "four_rooms", [6])
    lb = _tiny_run(store, "lb-run", "locobot", [4])
    data = trajectories(store.url, s3_endpoint_url=s3_endpoint)
    table = data.to_table(columns=["env", "obs_2"]).to_pandas()
    assert table.groupby("env").size().to_dict() == {"four_rooms": 6, "locobot": 4}
    np.testing.assert_array_equal(table.loc[table["env"] == "locobot", "obs_2"], lb[ShardKey(0)]["obs_2"])


# ---- 4. evaluation rollouts ----------------------------------------------------------------

def _policy(seed: int = 0):
    from gear_core.config import NetworkConfig, PolicyConfig
    from gear_core.policy import GoalPolicy

    spec = env_spec("four_rooms")
    return GoalPolicy(spec.low, spec.high, spec.n_actions,
                      PolicyConfig(network=NetworkConfig(hidden=(16,), fourier_scale=0)), seed=seed)


def test_an_evaluation_keeps_every_rollout_and_each_replays_in_the_env(tmp_path):
    from gear_core.evaluation import evaluate_policy
    from tasks.buffer import evaluation_frame

    policy = _policy()
    sampled = evaluate_policy(lambda: make_env("four_rooms"), policy, 4, np.random.default_rng(1), temperature=1.0)
    greedy = evaluate_policy(lambda: make_env("four_rooms"), policy, 3, np.random.default_rng(2))
    env = make_env("four_rooms")
    for result in (sampled, greedy):
        assert len(result.trajectories) == len(result.actions) == len(result.success)
        np.testing.assert_array_equal(result.first_trajectory, result.trajectories[0])
        for e, states in enumerate(result.trajectories):
            acts, dist, reached = result.actions[e], result.distances[e], result.reached[e]
            assert len(states) == len(dist) == len(reached) == len(acts) + 1 == result.steps[e] + 1
            assert dist[-1] == result.final_distance[e] and reached[-1] == result.success[e]
            assert not reached[:-1].any()  # a rollout stops at its first success
            env.reset(options={"state": states[0], "goal": result.goal})
            for t, a in enumerate(acts):
                np.testing.assert_array_equal(env.step(int(a))[0]["observation"], states[t + 1])
            np.testing.assert_allclose(dist, env.oracle_distance(states, result.goal))

    frame = evaluation_frame("ev", 3, 1200, {"sampled": sampled, "greedy": greedy})
    assert len(frame) == int((sampled.steps + 1).sum() + (greedy.steps + 1).sum())
    for (mode, e), rows in frame.groupby(["mode", "episode"]):
        result = {"sampled": sampled, "greedy": greedy}[mode]
        np.testing.assert_array_equal(rows[["obs_0", "obs_1"]].to_numpy(), result.trajectories[e])
        assert rows["action"].iloc[:-1].tolist() == result.actions[e].tolist() and pd.isna(rows["action"].iloc[-1])
        assert (rows[["goal_0", "goal_1"]].to_numpy() == [0.25, 0.25]).all()
        assert rows["t"].tolist() == list(range(len(rows))) and rows["is_success"].iloc[-1] == result.success[e]

    store = LocalBlobStore(tmp_path)
    run = RunStore(store, "ev")
    run.write_state({"config": {"env": "four_rooms"}, "mlflow_run_id": "none"})
    key = run.write_evaluation(3, frame, env_steps=1200, temperature=1.0)
    assert key == "runs/ev/evaluations/eval-000003.parquet" and run.evaluation_rounds() == [3]
    pd.testing.assert_frame_equal(run.read_evaluation(3), frame)
    meta = file_metadata(store.get_bytes(key))
    assert meta["kind"] == "evaluations" and (meta["round"], meta["env_steps"], meta["temperature"]) == (3, 1200, 1.0)
    assert meta["columns"]["obs_1"] == "state before the action: y (unitless)" and "mode" in meta["columns"]
    with pytest.raises(FileExistsError, match="the evaluation of round 3 of run ev exists already"):
        run.write_evaluation(3, frame)


# ---- 4 and 5 in a real run: evaluation files, described shards, a self-contained run.json ---

@pytest.fixture(scope="module")
def tiny_run(prefect_harness, tmp_path_factory):
    from flows.gear_flow import gear_run_flow
    from tests.test_flow import _overrides

    data_dir = tmp_path_factory.mktemp("described")
    before = time.time()
    summary = gear_run_flow(steps=1200, seed=3, data_dir=str(data_dir), run_id="described", overrides=_overrides())
    return data_dir, summary, before


def test_a_run_stores_every_evaluation_rollout_once(tiny_run):
    from infra.tracking import client_for

    data_dir, summary, _ = tiny_run
    run = RunStore(LocalBlobStore(data_dir), "described")
    assert run.evaluation_rounds() == [0, 2]  # round 0, every eval_every_rounds (2), the last
    client = client_for(summary["tracking_uri"])
    for r, step in ((0, 400), (2, 1200)):
        rollouts = run.read_evaluation(r)
        assert sorted(rollouts["mode"].unique()) == ["greedy", "memory", "sampled"]
        assert rollouts.groupby("mode")["episode"].nunique().to_dict() == {"greedy": 3, "memory": 3, "sampled": 3}
        assert (rollouts["env_steps"] == step).all() and (rollouts["round"] == r).all()
        per_episode = rollouts.groupby(["mode", "episode"])["is_success"].any().groupby("mode").mean()
        for mode, key in (("sampled", "eval_success_rate"), ("greedy", "eval_greedy_success_rate"),
                          ("memory", "eval_memory_success_rate")):
            logged = [m.value for m in client.get_metric_history(summary["mlflow_run_id"], key) if m.step == step]
            assert logged == [per_episode[mode]], (r, mode)  # the file holds the rollouts the metric counted
        steps = rollouts.groupby(["mode", "episode"]).size() - 1
        logged_steps = [m.value for m in client.get_metric_history(summary["mlflow_run_id"], "eval_mean_steps")
                        if m.step == step]
        assert logged_steps == [steps["sampled"].mean()]
        meta = file_metadata(run.store.get_bytes(run.evaluation_key(r)))
        assert meta["kind"] == "evaluations" and meta["env"] == "four_rooms" and meta["env_steps"] == step
        assert meta["temperature"] == 1.0 and meta["code_version"] == code_version()


def test_an_evaluation_found_finished_or_half_finished_does_not_write_its_rollouts_again(tiny_run):
    from flows.gear_flow import load_run_context
    from tasks.evaluate import evaluate

    data_dir, _, _ = tiny_run
    ctx = load_run_context(str(data_dir), "described")
    path = data_dir / "runs/described/evaluations/eval-000002.parquet"
    stored, stamp = path.read_bytes(), path.stat().st_mtime_ns
    recorded = ctx.store.read_record("evaluate-000002")
    assert evaluate(ctx, 2, 1200)["metrics"] == recorded["metrics"]  # finished: its record answers
    assert path.stat().st_mtime_ns == stamp
    record = data_dir / "runs/described/records/evaluate-000002.json"
    record.rename(record.with_name("evaluate-000002.json.kept"))  # killed after the rollouts, before the record
    try:
        again = evaluate(ctx, 2, 1200)["metrics"]
    finally:
        record.with_name("evaluate-000002.json.kept").replace(record)
    assert {k: v for k, v in again.items() if not k.startswith("time_")} == \
        {k: v for k, v in recorded["metrics"].items() if not k.startswith("time_")}
    assert path.read_bytes() == stored and path.stat().st_mtime_ns == stamp


def test_the_runs_shards_and_labels_say_what_they_hold(tiny_run):
    data_dir, _, _ = tiny_run
    run = RunStore(LocalBlobStore(data_dir), "described")
    for key in run.shards():
        meta = file_metadata(run.store.get_bytes(run.shard_key(key)))
        assert (meta["round"], meta["collector"], meta["env"]) == (key.round, key.collector, "four_rooms")
        assert meta["columns"]["obs_1"] == "state before the action: y (unitless)"
        assert set(meta["columns"]) == set(run.read_shard(key).columns)  # every column the collector wrote
    label_meta = [file_metadata(run.store.get_bytes(k)) for k in run.label_keys()]
    assert len(label_meta) == 3 and all(m["kind"] == "labels" and m["env"] == "four_rooms" for m in label_meta)
    assert file_metadata(run.store.get_bytes(f"{run.base}/requests/round-000001.parquet"))["request_id"] == "round-000001"


def test_run_json_describes_the_run_on_its_own(tiny_run):
    data_dir, summary, before = tiny_run
    state = json.loads((data_dir / "runs/described/run.json").read_text())
    assert (state["run_id"], state["env"], state["method"]) == ("described", "four_rooms", "gear")
    assert state["data_dir"] == str(Path(data_dir).resolve())
    created = time.mktime(time.strptime(state["created_at"], "%Y-%m-%dT%H:%M:%SZ")) - time.timezone
    assert before - 1 <= created <= time.time()
    assert state["code_version"] == code_version()
    assert state["env_spec"] == env_spec("four_rooms").facts() and state["env_spec"]["state_dim"] == 2
    assert state["mlflow_run_id"] == summary["mlflow_run_id"] and state["completed_rounds"] == 2


def test_an_old_run_json_resumes_and_gains_the_description(prefect_harness, tmp_path):
    from flows.gear_flow import build_config, open_run
    from gear_core.config import RunConfig
    from infra.tracking import client_for

    shutil.copytree(FIXTURE / "runs", tmp_path / "runs")
    path = tmp_path / "runs/old-layout/run.json"
    old = json.loads(path.read_text())
    assert not {"run_id", "env", "created_at", "code_version", "env_spec"} & set(old)
    tracking_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"  # the fixture keeps no MLflow store: a fresh run stands in
    client = client_for(tracking_uri)
    mlflow_run = client.create_run(client.create_experiment("gear-four_rooms"))
    path.write_text(json.dumps(old | {"mlflow_run_id": mlflow_run.info.run_id, "tracking_uri": tracking_uri}))
    config = build_config("four_rooms", "gear", "oracle", 1600, 5, {})
    ctx, first = open_run(config, str(tmp_path), None, "old-layout")
    assert first == old["completed_rounds"] + 1
    state = json.loads(path.read_text())
    stored = json.loads(json.dumps(RunConfig.from_dict(old["config"]).to_dict()))
    assert state["config"] == stored | {"steps": 1600} and state["config"]["seed"] == 5  # the stored config, new budget
    assert (state["run_id"], state["env"], state["method"]) == ("old-layout", "four_rooms", "gear")
    assert state["created_at"] == time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(mlflow_run.info.start_time / 1000))
    assert state["env_spec"]["state_names"] == ["x", "y"] and state["code_version"] == code_version()
    assert ctx.store.read_state() == state


def test_package_versions_read_from_folder_names_match_each_packages_metadata():
    """packages.txt's versions come from the ``name-version.dist-info`` folder names
    (parsing 220 METADATA files took a second of every new run's start): the same
    names and versions as the metadata itself, under PEP 503's normalised names."""
    from importlib import metadata

    from infra.provenance import package_versions

    listed = package_versions()
    expected = {re.sub(r"[-_.]+", "-", d.metadata["Name"] or "").lower(): d.version for d in metadata.distributions()}
    expected.pop("", None)
    assert listed == dict(sorted(expected.items())) and len(listed) > 100
    assert listed["opencv-python-headless"] == metadata.version("opencv-python-headless")
