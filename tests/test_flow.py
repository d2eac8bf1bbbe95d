"""The whole pipeline under Prefect's test harness, tracked in a real MLflow store."""

import glob
import os

import numpy as np
import pandas as pd
import pytest

from flows.cli import main as cli_main
from flows.gear_flow import gear_run_flow
from infra.checkpoints import policy_from_bytes
from infra.tracking import client_for, download_bytes

TINY = {
    "round_steps": 400,
    "warmup_steps": 400,
    "labels_per_round": 40,
    "eval_every_rounds": 2,
    "eval_episodes": 3,
    "policy.updates_per_round": 20,
    "policy.network": {"hidden": (32, 32), "fourier_scale": 4},
    "proximity.steps": 20,
    "proximity.network": {"hidden": (32, 32), "fourier_scale": 4},
    "exploration.n_candidates": 100,
    "eval_video_frames": 8,
}


def _overrides():
    from gear_core.config import NetworkConfig

    out = dict(TINY)
    out["policy.network"] = NetworkConfig(**TINY["policy.network"])
    out["proximity.network"] = NetworkConfig(**TINY["proximity.network"])
    return out


@pytest.fixture(scope="module")
def tiny_run(prefect_harness, tmp_path_factory):
    data_dir = str(tmp_path_factory.mktemp("gear-data"))
    state = gear_run_flow(steps=1200, seed=3, data_dir=data_dir, run_id="tiny", overrides=_overrides(),
                          return_state=True)
    return data_dir, state


def test_shards_are_written_and_readable_with_pandas(tiny_run):
    data_dir, _ = tiny_run
    files = sorted(glob.glob(os.path.join(data_dir, "runs", "tiny", "trajectories", "*.parquet")))
    assert [os.path.basename(f) for f in files] == [f"shard-{i:06d}-c000.parquet" for i in range(3)]
    df = pd.concat([pd.read_parquet(f) for f in files])
    assert {"obs_0", "obs_1", "next_obs_0", "action", "goal_0", "subgoal_0", "random_exploration",
            "episode", "step", "direction", "oracle_distance"} <= set(df.columns)
    assert df["action"].between(0, 8).all()
    # by default (exploration.keep_blocked on) steps that did not move the robot are
    # stored too, for the policy's blocked-move term: each one is the no-op or a move
    # the env refuses from that state
    from envs import make_env

    moved = np.hypot(df["next_obs_0"] - df["obs_0"], df["next_obs_1"] - df["obs_1"])
    still = df[moved == 0]
    assert 0 < len(still) < len(df)
    env = make_env("four_rooms")
    for _, row in still.head(50).iterrows():
        env.reset(seed=0, options={"state": np.array([row["obs_0"], row["obs_1"]]), "goal": env.forward_goal})
        env.step(int(row["action"]))
        assert np.allclose(env.state, [row["obs_0"], row["obs_1"]])
    # reset-free: each shard starts where the previous one ended
    first = [pd.read_parquet(f).iloc[0] for f in files]
    last = [pd.read_parquet(f).iloc[-1] for f in files]
    for prev, nxt in zip(last[:-1], first[1:]):
        assert np.hypot(nxt["obs_0"] - prev["next_obs_0"], nxt["obs_1"] - prev["next_obs_1"]) <= 0.0708


def test_mlflow_run_holds_metrics_params_and_a_loadable_policy(tiny_run):
    data_dir, state = tiny_run
    summary = state.result()
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.params["method"] == "gear" and run.data.params["policy.updates_per_round"] == "20"
    hist = client.get_metric_history(run.info.run_id, "eval_success_rate")
    assert [m.step for m in hist] == [400, 1200]  # rounds 0 and 2, step = env steps
    assert all(0.0 <= m.value <= 1.0 for m in hist)
    for key in ("labels_total", "policy_loss", "proximity_heldout_accuracy", "fraction_candidates_reachable",
                "fraction_subgoals_reached", "eval_mean_oracle_distance"):
        assert key in run.data.metrics, key
    assert run.data.metrics["labels_total"] == 120
    # the effective values of "the env's" defaults, the env's facts, the code and its packages
    from envs import env_spec
    from infra.provenance import code_version

    spec = env_spec("four_rooms")
    assert run.data.params["density.bins"] == "()" and run.data.params["effective.density.bins"] == str(spec.density_bins)
    assert run.data.params["effective.exploration.episode_length"] == str(spec.episode_length) != "0"
    assert run.data.params["max_labels"] == "None" and run.data.params["effective.max_labels"] == "300"  # the env's
    assert run.data.params["effective.labels_per_round"] == "40"  # TINY's
    assert run.data.params["policy.ema_decay"] == "None" and run.data.params["effective.policy.ema_decay"] == "0.995"
    assert (run.data.params["policy.blocked_weight"] == "None"
            and run.data.params["effective.policy.blocked_weight"] == "3.0")  # Four Rooms'
    assert (run.data.params["exploration.goal_when_reachable"] == "None"
            and run.data.params["effective.exploration.goal_when_reachable"] == "True")  # Four Rooms'
    assert run.data.params["env.success_threshold"] == str(spec.success_threshold)
    assert run.data.tags.get("mlflow.source.git.commit") == code_version()["git_commit"]
    assert run.data.tags["gear.package.torch"] == __import__("torch").__version__
    packages = download_bytes(summary["tracking_uri"], run.info.run_id, "environment/packages.txt").decode()
    assert f"mlflow=={__import__('mlflow').__version__}\n" in packages and "prefect==" in packages
    arts = {a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}
    assert "checkpoints/policy-000002.pt" in arts and "checkpoints/density-000002.pt" in arts
    policy, _ = policy_from_bytes(download_bytes(summary["tracking_uri"], run.info.run_id, "checkpoints/policy-000002.pt"))
    a = policy.act(np.array([[0.4, -0.4]]), np.array([[0.25, 0.25]]), np.random.default_rng(0))
    assert a.shape == (1,) and 0 <= a[0] < 9
    videos = [a.path for a in client.list_artifacts(run.info.run_id, "eval_videos")]
    assert videos and videos[-1].endswith(".webm")
    assert summary["labels_used"] == 120 and summary["env_steps"] == 1200


def test_the_success_curve_figure_is_logged_and_drawn_from_the_evaluations(tiny_run, tmp_path):
    from matplotlib.image import imread

    from infra.run_figures import success_curve_png

    _, state = tiny_run
    summary = state.result()
    png = download_bytes(summary["tracking_uri"], summary["mlflow_run_id"], "figures/success_curve.png")
    (tmp_path / "curve.png").write_bytes(png)
    image = imread(tmp_path / "curve.png")
    assert image.shape == (440, 704, 4)  # 6.4 x 4.0 inches at 110 dpi
    # the figure is a function of the logged evaluations: drawn again from them, the same pixels
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])

    def history(key):
        return [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, key)]

    again = success_curve_png("four_rooms / gear / seed 3", history("eval_success_rate"), history("eval_success_low"),
                              history("eval_success_high"), history("eval_greedy_success_rate"),
                              deployable_step=int(run.data.tags["gear.deployable_env_steps"]), episodes=3,
                              memory=history("eval_memory_success_rate"))
    (tmp_path / "again.png").write_bytes(again)
    assert np.array_equal(imread(tmp_path / "again.png"), image)
    blank = success_curve_png("four_rooms / gear / seed 3", [(400, 0.5), (1200, 1.0)])
    (tmp_path / "blank.png").write_bytes(blank)
    assert not np.array_equal(imread(tmp_path / "blank.png"), image)
    with pytest.raises(ValueError, match="needs at least one evaluation"):
        success_curve_png("x", [])


def test_the_deployable_policy_is_registered_and_loads_with_pyfunc(tiny_run):
    import mlflow

    from envs import make_env
    from gear_core.evaluation import wilson_interval

    data_dir, state = tiny_run
    summary = state.result()
    uri, run_id = summary["tracking_uri"], summary["mlflow_run_id"]
    client = client_for(uri)
    run = client.get_run(run_id)
    logged = client.search_logged_models([run.info.experiment_id], filter_string="tags.`gear.run_id` = 'tiny'")
    assert sorted(int(m.tags["gear.round"]) for m in logged) == [0, 2]  # one model per evaluation
    assert all(str(m.status) == "READY" and m.source_run_id == run_id for m in logged)
    # the rule: the best lower 95% bound of success from rho_0, ties to the later evaluation
    hist = client.get_metric_history(run_id, "eval_success_rate")
    lows = {m.step: wilson_interval(round(m.value * 3), 3)[0] for m in hist}
    chosen_step = max(lows, key=lambda s: (round(lows[s], 9), s))
    assert run.data.tags["gear.deployable_env_steps"] == str(chosen_step)
    chosen = run.data.tags["gear.deployable_checkpoint"]
    assert chosen == {400: "policy-000000.pt", 1200: "policy-000002.pt"}[chosen_step]
    version = client.get_model_version_by_alias("gear-four_rooms-gear", "run-tiny")
    assert version.tags["gear.checkpoint"] == chosen and version.run_id == run_id
    assert run.data.tags["gear.deployable_model_uri"] == f"models:/gear-four_rooms-gear/{version.version}"

    previous = mlflow.get_tracking_uri(), mlflow.get_registry_uri()
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    try:
        model = mlflow.pyfunc.load_model("models:/gear-four_rooms-gear@run-tiny")
    finally:
        mlflow.set_tracking_uri(previous[0])
        mlflow.set_registry_uri(previous[1])
    assert model.metadata.get_input_schema().input_names() == ["state_0", "state_1", "goal_0", "goal_1"]
    assert model.metadata.get_output_schema().input_names() == ["action"]
    policy, _ = policy_from_bytes(download_bytes(uri, run_id, f"checkpoints/{chosen}"))
    env = make_env("four_rooms")
    s = env.reset(seed=0)[0]["observation"]
    rng = np.random.default_rng(0)
    moved = 0
    for _ in range(30):  # the registered model acts in the env as the checkpoint's policy does
        frame = pd.DataFrame([list(s) + list(env.forward_goal)], columns=["state_0", "state_1", "goal_0", "goal_1"])
        action = int(model.predict(frame, params={"temperature": 0.0})["action"].iloc[0])
        assert action == int(policy.act(np.asarray([s]), np.asarray([env.forward_goal]), rng, temperature=0.0)[0])
        nxt = env.step(action)[0]["observation"]
        moved += bool(np.linalg.norm(nxt - s) > 0)
        s = nxt
    assert moved > 0
    sampled = model.predict(pd.DataFrame(np.zeros((200, 4)), columns=["state_0", "state_1", "goal_0", "goal_1"]),
                            params={"temperature": 1.0, "seed": 1})["action"]
    assert sampled.between(0, 8).all() and sampled.nunique() > 1


def test_gear_export_hands_out_the_deployable_policy(tiny_run, tmp_path, capsys):
    data_dir, state = tiny_run
    summary = state.result()
    run = client_for(summary["tracking_uri"]).get_run(summary["mlflow_run_id"])
    chosen = run.data.tags["gear.deployable_checkpoint"]
    out = tmp_path / "deploy.pt"
    assert cli_main(["export", "--run-id", "tiny", "--data-dir", data_dir, "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"policy of round {int(chosen[7:13])} (the deployable one" in said and "models:/gear-four_rooms-gear/" in said
    exported, ck = policy_from_bytes(out.read_bytes())
    assert ck["optimizer"] is None  # acting weights only
    original, _ = policy_from_bytes(download_bytes(summary["tracking_uri"], summary["mlflow_run_id"], f"checkpoints/{chosen}"))
    states = np.random.default_rng(0).uniform(-0.6, 0.6, (64, 2))
    goals = np.tile([0.25, 0.25], (64, 1))
    rng = np.random.default_rng(0)
    assert (exported.act(states, goals, rng) == original.act(states, goals, rng)).all()
    assert cli_main(["export", "--run-id", "tiny", "--data-dir", data_dir, "--out", str(out)]) == 2
    assert "the file exists" in capsys.readouterr().err
    assert cli_main(["export", "--run-id", "tiny", "--data-dir", data_dir, "--round", "7", "--out", str(tmp_path / "x")]) == 2
    assert "--round 7: run 'tiny' has no policy checkpoint of that round; accepted: 0..2" in capsys.readouterr().err


def test_each_of_the_six_tasks_ran_under_prefect(tiny_run):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    _, state = tiny_run
    flow_run_id = state.state_details.flow_run_id
    with get_client(sync_client=True) as client:
        runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])), limit=200)
    completed = {}
    for tr in runs:
        if tr.state and tr.state.is_completed():
            name = tr.name.rsplit("-", 1)[0]
            completed[name] = completed.get(name, 0) + 1
    for name, n in {"collect": 3, "label_request": 3, "train_policy": 3, "train_density": 3,
                    "train_proximity": 3, "evaluate": 2}.items():
        assert completed.get(name) == n, (name, completed)


def test_a_stopped_run_resumes_without_losing_or_repeating_anything(prefect_harness, tmp_path):
    data_dir = str(tmp_path)
    first = gear_run_flow(steps=800, seed=1, data_dir=data_dir, run_id="resume-me", overrides=_overrides())
    shard0 = pd.read_parquet(os.path.join(data_dir, "runs/resume-me/trajectories/shard-000001-c000.parquet"))
    second = gear_run_flow(steps=1600, seed=1, data_dir=data_dir, run_id="resume-me", overrides=_overrides())
    assert second["mlflow_run_id"] == first["mlflow_run_id"]
    files = sorted(glob.glob(os.path.join(data_dir, "runs/resume-me/trajectories/*.parquet")))
    assert len(files) == 4
    pd.testing.assert_frame_equal(shard0, pd.read_parquet(files[1]))
    steps = [m.step for m in client_for(second["tracking_uri"]).get_metric_history(second["mlflow_run_id"], "env_steps")]
    assert steps == [400, 800, 1200, 1600]
    assert second["labels_used"] == 4 * 40


def test_cli_rejects_bad_input_with_a_clear_message(prefect_harness, tmp_path, capsys):
    assert cli_main(["run", "--env", "mars", "--data-dir", str(tmp_path)]) == 2
    assert "unknown env 'mars'; accepted: " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["run", "--method", "sarsa"])
    assert "invalid choice: 'sarsa'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["run", "--steps", "-10"])
    assert "-10 is not accepted: the step budget must be a positive integer" in capsys.readouterr().err
    assert cli_main(["run", "--env", "locobot", "--set", "density.bins=[12,8]", "--data-dir", str(tmp_path)]) == 2
    assert "density.bins (12, 8) must give one count per state dimension of locobot (3)" in capsys.readouterr().err
    assert cli_main(["run", "--set", "exploration.episode_length=-3", "--data-dir", str(tmp_path)]) == 2
    assert "ExplorationConfig.episode_length must be >= 0 (0: the env's), got -3" in capsys.readouterr().err
    assert cli_main(["run", "--set", "demos=4", "--data-dir", str(tmp_path)]) == 2
    assert ("demos=4: env 'four_rooms' has no teleoperation script; envs that take demos: kitchen, pusher"
            in capsys.readouterr().err)
    assert cli_main(["run", "--env", "pusher", "--set", "demos=-1", "--data-dir", str(tmp_path)]) == 2
    assert "demos (teleoperated warm-start trajectories) must be an integer >= 0, got -1" in capsys.readouterr().err
    assert cli_main(["run", "--env", "pusher", "--set", "policy.demo_fraction=0.25", "--data-dir", str(tmp_path)]) == 2
    assert "policy.demo_fraction=0.25 needs demos > 0" in capsys.readouterr().err
    assert cli_main(["run", "--env", "kitchen", "--set", "demos=4", "--set", "demo_noise=0.2",
                     "--data-dir", str(tmp_path)]) == 2
    assert ("demo_noise=0.2 needs demos > 0 on an env whose teleoperation script plans again after a "
            "disturbance; envs that take it: pusher" in capsys.readouterr().err)
    assert cli_main(["run", "--set", "policy.name_made_moves=true", "--data-dir", str(tmp_path)]) == 2
    assert ("policy.name_made_moves=true: env 'four_rooms' has no model of the moves its steps make; "
            "envs that take it: pusher" in capsys.readouterr().err)
    assert cli_main(["run", "--set", "policy.lr=abc", "--data-dir", str(tmp_path)]) == 2
    assert "--set policy.lr='abc' is not accepted: policy.lr takes a number" in capsys.readouterr().err
    assert cli_main(["run", "--set", "policy.network.hidden=[64,-1]", "--data-dir", str(tmp_path)]) == 2
    assert "NetworkConfig.hidden must be positive widths, got (64, -1)" in capsys.readouterr().err
    assert cli_main(["run", "--set", "policy.nope=1", "--data-dir", str(tmp_path)]) == 2
    assert "unknown config field 'policy.nope'; accepted under policy: network, lr, batch_size," in capsys.readouterr().err
    assert cli_main(["run", "--set", "collectors=true", "--data-dir", str(tmp_path)]) == 2
    assert "--set collectors=True is not accepted: collectors takes an integer" in capsys.readouterr().err
    bad_id = tmp_path / "bad-id"
    assert cli_main(["run", "--run-id", "bad id!", "--data-dir", str(bad_id)]) == 2
    assert "run id 'bad id!'" in capsys.readouterr().err and not (bad_id / "mlflow.db").exists()
    assert cli_main(["run", "--tracking-uri", "foo://bar", "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--tracking-uri 'foo://bar': MLflow has no tracking store for foo://" in err and len(err.splitlines()) == 1
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert cli_main(["run", "--data-dir", str(blocker / "data")]) == 2
    assert f"data dir {str(blocker / 'data')!r} cannot be created" in capsys.readouterr().err


def test_overrides_reach_any_depth_typed():
    from flows.gear_flow import build_config

    config = build_config("four_rooms", "gear", "oracle", 1000, 0, {
        "policy.network.hidden": [64, 64], "policy.lr": "1e-3", "proximity.network": {"hidden": [8], "fourier_scale": 0},
        "collect_ahead": True, "exploration.epsilon": 0})
    assert config.policy.network.hidden == (64, 64) and config.policy.lr == 0.001
    assert config.proximity.network.hidden == (8,) and config.proximity.network.fourier_scale == 0
    assert config.collect_ahead is True and isinstance(config.exploration.epsilon, float)
    assert config.policy.network.fourier_scale == 40  # the untouched sibling keeps its value


def test_resuming_with_another_method_is_refused_and_keeps_the_data(tiny_run, capsys):
    data_dir, _ = tiny_run
    before = sorted(glob.glob(os.path.join(data_dir, "runs/tiny/**/*"), recursive=True))
    assert cli_main(["run", "--run-id", "tiny", "--method", "huge", "--seed", "3", "--data-dir", data_dir]) == 2
    assert "run 'tiny' exists with method='gear', not 'huge'" in capsys.readouterr().err
    assert cli_main(["run", "--run-id", "tiny", "--seed", "3", "--data-dir", data_dir,
                     "--set", "policy.updates_per_round=20", "--set", "policy.lr=0.001"]) == 2
    assert ("run 'tiny' exists with policy.lr=0.0005, not 0.001; a resumed run keeps its config"
            in capsys.readouterr().err)
    assert sorted(glob.glob(os.path.join(data_dir, "runs/tiny/**/*"), recursive=True)) == before


def answer_like_the_oracle(queue, n: int, annotator: str) -> None:
    """``annotator`` answers ``n`` of the page's questions on Four Rooms as the oracle would."""
    env = __import__("envs").make_env("four_rooms")
    for _ in range(n):
        lease = queue.next(annotator)
        row = queue._pairs[[p for p in queue._order if queue._pairs[p]["goal_key"] == lease["goal_key"]
                            and lease["left_key"] in (queue._pairs[p]["i_key"], queue._pairs[p]["j_key"])][0]]
        left_is_i = lease["left_key"] == row["i_key"]
        d_i = env.oracle_distance(np.asarray(row["s_i"]), np.asarray(row["goal"]))
        d_j = env.oracle_distance(np.asarray(row["s_j"]), np.asarray(row["goal"]))
        closer_left = (d_i < d_j) == left_is_i
        assert queue.answer(lease["lease_id"], "left" if closer_left else "right", annotator) == "ok"


def test_web_labels_arrive_asynchronously_and_never_block_the_run(prefect_harness, tmp_path):
    """Nobody answers during the first rounds: the run goes on. Answers given later,
    between two invocations, are used by the next train_proximity."""
    from infra.blob_store import LocalBlobStore
    from infra.label_web import LabelQueue
    from infra.shards import RunStore

    data_dir = str(tmp_path)
    first = gear_run_flow(steps=800, seed=2, labeler="web", data_dir=data_dir, run_id="web-run", overrides=_overrides())
    client = client_for(first["tracking_uri"])
    assert first["labels_used"] == 0
    assert not client.get_metric_history(first["mlflow_run_id"], "proximity_heldout_accuracy")
    run = RunStore(LocalBlobStore(data_dir), "web-run")
    queue = LabelQueue(run)
    assert queue.waiting() == 2 * 40  # two rounds of requests queued for the page
    answer_like_the_oracle(queue, 25, "alice")  # a person answers 25 of them, like the oracle would
    second = gear_run_flow(steps=1200, seed=2, labeler="web", data_dir=data_dir, run_id="web-run", overrides=_overrides())
    assert second["mlflow_run_id"] == first["mlflow_run_id"] and second["labels_used"] == 25
    hist = client.get_metric_history(second["mlflow_run_id"], "proximity_labels")
    assert [m.value for m in hist] == [25]
    assert client.get_metric_history(second["mlflow_run_id"], "annotators_distinct")[-1].value == 1


@pytest.mark.parametrize("env_name", ["locobot", "pusher", "kitchen"])
def test_the_pipeline_runs_end_to_end_on_each_mujoco_env(prefect_harness, tmp_path, env_name):
    over = _overrides() | {"round_steps": 150, "warmup_steps": 150, "labels_per_round": 20, "eval_episodes": 2,
                           "eval_every_rounds": 1} | ({"demos": 1} if env_name == "pusher" else {}) \
        | ({"density.autoregressive.steps_per_fit": 20, "density.autoregressive.hidden": (32,)}
           if env_name in ("kitchen", "locobot") else {})
    summary = gear_run_flow(env=env_name, steps=300, seed=0, data_dir=str(tmp_path), run_id=f"{env_name}-tiny",
                            overrides=over)
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    # gear's density: the env's choice where the config leaves it (the autoregressive one on Kitchen
    # and LoCoBot)
    assert run.data.params["density.kind"] == ("tabular" if env_name == "pusher" else "autoregressive")
    assert client.get_experiment(run.info.experiment_id).name == f"gear-{env_name}"
    assert [m.step for m in client.get_metric_history(run.info.run_id, "eval_success_rate")] == [150, 300]
    assert "proximity_heldout_accuracy" in run.data.metrics and "fraction_candidates_reachable" in run.data.metrics
    # the acting average's decay the policy was trained with: the env's (0.999 on LoCoBot)
    assert run.data.metrics["policy_ema_decay"] == (0.999 if env_name == "locobot" else 0.995)
    videos = [a.path for a in client.list_artifacts(run.info.run_id, "eval_videos")]
    assert len(videos) == 2
    shard = pd.read_parquet(os.path.join(str(tmp_path), f"runs/{env_name}-tiny/trajectories/shard-000001-c000.parquet"))
    from envs import make_env

    d = make_env(env_name).spec_.state_dim
    assert {f"obs_{k}" for k in range(d)} <= set(shard.columns) and f"obs_{d}" not in shard.columns
    if env_name == "pusher":  # the warm start begins with the teleoperated demo, then random steps
        warm = pd.read_parquet(os.path.join(str(tmp_path), f"runs/{env_name}-tiny/trajectories/shard-000000-c000.parquet"))
        demo = warm[warm["episode"] == 0]
        assert demo["is_success"].iloc[-1] and demo["teleop"].all() and not demo["random_exploration"].any()
        rest = warm[warm["episode"] > 0]
        assert rest["random_exploration"].all() and not rest["teleop"].any() and len(demo) > 60
        first = client.get_metric_history(run.info.run_id, "demo_goals_reached")
        assert [(m.step, m.value) for m in first] == [(150, 1.0)]


def test_label_serve_refuses_an_unknown_run(tiny_run, capsys):
    data_dir, _ = tiny_run
    assert cli_main(["label", "serve", "--run-id", "nope", "--data-dir", data_dir]) == 2
    assert "no run 'nope' under" in capsys.readouterr().err


def test_the_evaluation_video_plays_in_chromium_from_the_mlflow_server(tiny_run, tmp_path):
    """The video as the MLflow UI serves it (``/get-artifact`` of an ``mlflow server``
    over the run's store) loads to readyState 4 in headless Chromium; the same frames
    as OpenCV's mp4 (``mp4v``) do not (the control: the check can fail)."""
    import base64

    import cv2
    from playwright.sync_api import sync_playwright

    from infra.tracking import default_artifact_root
    from infra.tracking_server import local_tracking_server
    from tests.test_label_web import _launch_chromium

    data_dir, state = tiny_run
    summary = state.result()
    backend = summary["tracking_uri"]
    client = client_for(backend)
    video = [a.path for a in client.list_artifacts(summary["mlflow_run_id"], "eval_videos")][-1]
    mp4 = tmp_path / "control.mp4"
    writer = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 64))
    for i in range(10):
        writer.write(np.full((64, 64, 3), 20 * i, np.uint8))
    writer.release()
    load = """async (src) => {
        const v = document.createElement('video'); v.muted = true; v.preload = 'auto'; v.src = src;
        document.body.appendChild(v);
        const outcome = await new Promise((done) => {
            v.oncanplaythrough = () => done('ready'); v.onerror = () => done('error ' + (v.error && v.error.code));
            setTimeout(() => done('timeout'), 20000); });
        return {outcome, readyState: v.readyState, canPlay: v.canPlayType('video/webm; codecs="vp8"')}; }"""
    with local_tracking_server(backend, default_artifact_root(backend)) as uri, sync_playwright() as p:
        browser = _launch_chromium(p)
        try:
            page = browser.new_page()
            page.goto(f"{uri}/health")
            src = f"{uri}/get-artifact?path={video}&run_uuid={summary['mlflow_run_id']}"
            played = page.evaluate(load, src)
            control = page.evaluate(load, "data:video/mp4;base64," + base64.b64encode(mp4.read_bytes()).decode())
        finally:
            browser.close()
    assert played == {"outcome": "ready", "readyState": 4, "canPlay": "probably"}, played
    assert control["outcome"] == "error 4" and control["readyState"] == 0, control


def test_ranked_queries_ask_about_the_states_the_latest_proximity_model_ranks_closest(prefect_harness, tmp_path):
    from envs import make_env
    from gear_core.config import RunConfig
    from infra.blob_store import LocalBlobStore
    from infra.checkpoints import proximity_from_bytes
    from infra.shards import RunStore
    from tasks.buffer import frame_states

    over = _overrides() | {"label_queries": "ranked", "label_top_fraction": 0.2, "eval_every_rounds": 5}
    gear_run_flow(steps=1200, seed=4, data_dir=str(tmp_path), run_id="ranked", overrides=over)
    run = RunStore(LocalBlobStore(tmp_path), "ranked")
    env = make_env("four_rooms")
    model, _ = proximity_from_bytes(run.store.get_bytes(run.checkpoint_key("proximity", 1)))
    pool = np.concatenate([frame_states(run.read_shard(k), "next_obs", 2) for k in run.shards()
                           if k.round <= 2][-RunConfig().label_pool_rounds:])
    asked = run.read_request("round-000002")
    for goal, rows in ((env.forward_goal, asked.iloc[::2]), (env.backward_goal, asked.iloc[1::2])):
        d = model.distance(pool, goal)
        cutoff = np.sort(d)[int(np.ceil(0.2 * len(pool))) - 1]
        d_i = model.distance(np.stack(rows["s_i"].to_numpy()), goal)
        assert (d_i <= cutoff + 1e-9).all()  # s_i among the 20% the round-1 model ranks closest
        assert np.allclose(np.stack(rows["goal"].to_numpy()), goal)
    first = run.read_request("round-000000")  # no model yet: uniform, as label_queries=random
    assert len(first) == 40 and len(asked) == 40
