"""The paper's RL baselines as methods of the same pipeline (issue 11): Human
Preferences, VICE and FBRL, each PPO (stable-baselines3) on its own reward, through the
same Prefect DAG, shards, MLflow run and evaluation."""

import os
import tempfile

import numpy as np
import pytest

from envs import make_env
from envs.goal_command import GoalCommandEnv
from flows.gear_flow import build_config, gear_run_flow
from gear_core.config import ClassifierConfig, NetworkConfig, PPOConfig, RunConfig
from gear_core.onpolicy import PPOGoalPolicy, Rollouts, minus_anchored_distance, ppo_update, segment_ends
from gear_core.parts import Method, register_method
from gear_core.vice import SuccessClassifier, train_classifier
from infra.blob_store import LocalBlobStore
from infra.checkpoints import policy_from_bytes
from infra.shards import RunStore, ShardKey
from infra.tracking import client_for, download_bytes
from tests.test_flow import _overrides, answer_like_the_oracle

SMALL_PPO = {"ppo.hidden": (32, 32), "ppo.n_epochs": 4}


def _run(data_dir, method: str, steps: int = 1200, labeler: str = "oracle", run_id: str | None = None):
    over = {**_overrides(), **SMALL_PPO, "eval_video_frames": 0}
    return gear_run_flow(method=method, labeler=labeler, steps=steps, seed=4, data_dir=str(data_dir),
                         run_id=run_id or method, overrides=over)


@pytest.mark.parametrize("method", ["fbrl", "vice", "human-preferences"])
def test_each_baseline_runs_the_dag_logs_success_and_a_loadable_checkpoint(prefect_harness, tmp_path, method):
    summary = _run(tmp_path, method)
    client = client_for(summary["tracking_uri"])
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED" and run.data.params["method"] == method
    assert run.data.params["ppo.n_epochs"] == "4" and run.data.params["ppo.gamma"] == "0.99"  # SB3's knobs as params
    hist = client.get_metric_history(run.info.run_id, "eval_success_rate")
    assert [m.step for m in hist] == [400, 1200] and all(0.0 <= m.value <= 1.0 for m in hist)
    # round 0 (the random warm start) builds the policy; rounds 1 and 2 update it on their own rollouts
    updated = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "ppo_updated")}
    assert updated == {400: 0.0, 800: 1.0, 1200: 1.0}
    rows = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "ppo_rows")}
    assert rows == {800: 400.0, 1200: 400.0}
    assert all(np.isfinite(m.value) for m in client.get_metric_history(run.info.run_id, "ppo_approx_kl"))
    # the shards are the acting policy's rollouts: every step stored, none random, acted with round r-1
    store = RunStore(LocalBlobStore(tmp_path), method)
    for r in (1, 2):
        df = store.read_shard(ShardKey(r, 0))
        assert len(df) == 400 and not df["random_exploration"].any() and set(df["policy_round"]) == {r - 1}
        assert (df[["goal_0", "goal_1"]].to_numpy() == df[["subgoal_0", "subgoal_1"]].to_numpy()).all()
    # the evaluated checkpoint from the MLflow run loads and acts; the update changed it
    policy, ck = policy_from_bytes(download_bytes(summary["tracking_uri"], run.info.run_id, "checkpoints/policy-000002.pt"))
    assert isinstance(policy, PPOGoalPolicy) and ck["learner"] == "ppo" and ck["optimizer"] is not None
    first, _ = policy_from_bytes(store.store.get_bytes(store.checkpoint_key("policy", 0)))
    s, g = np.array([[0.4, -0.4], [0.1, 0.3]]), np.array([[0.25, 0.25]])
    assert not np.allclose(policy.logits(s, g), first.logits(s, g))
    actions = policy.act(s, g, np.random.default_rng(0), temperature=0.0)
    assert actions.shape == (2,) and all(0 <= a < 9 for a in actions)
    labels = summary["labels_used"]
    assert labels == (120 if method == "human-preferences" else 0)  # 40 a round, only the method that uses them
    if method == "fbrl":  # the deployable PPO policy is a registered MLflow Model that acts as the checkpoint does
        import mlflow
        import pandas as pd

        chosen = run.data.tags["gear.deployable_checkpoint"]
        version = client.get_model_version_by_alias("gear-four_rooms-fbrl", f"run-{method}")  # (the run's client:
        assert version.tags["gear.checkpoint"] == chosen  # no process-wide registry URI involved)
        model = mlflow.pyfunc.load_model(version.source)
        frame = pd.DataFrame({"state_0": s[:, 0], "state_1": s[:, 1], "goal_0": 0.25, "goal_1": 0.25})
        deployed, _ = policy_from_bytes(store.store.get_bytes(f"{store.base}/checkpoints/{chosen}"))
        assert model.predict(frame, params={"temperature": 0.0})["action"].tolist() == \
            deployed.act(s, g, np.random.default_rng(0), temperature=0.0).tolist()
    if method == "vice":
        acc = client.get_metric_history(run.info.run_id, "classifier_positive_accuracy")
        assert len(acc) == 3 and "checkpoints/classifier-000002.pt" in {
            a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")}


def test_human_preferences_trains_on_labels_that_arrive_later_and_never_waits(prefect_harness, tmp_path):
    """Web labels: nobody answers during the first rounds, so there is no reward model
    and the PPO update is skipped while the run goes on; answers given between two
    invocations train the distance model, whose reward the next update uses."""
    from infra.label_web import LabelQueue

    first = _run(tmp_path, "human-preferences", steps=800, labeler="web", run_id="hp-web")
    client = client_for(first["tracking_uri"])
    assert first["labels_used"] == 0 and first["env_steps"] == 800
    updated = {m.step: m.value for m in client.get_metric_history(first["mlflow_run_id"], "ppo_updated")}
    assert updated == {400: 0.0, 800: 0.0}
    queue = LabelQueue(RunStore(LocalBlobStore(tmp_path), "hp-web"))
    answer_like_the_oracle(queue, 25, "bob")
    second = _run(tmp_path, "human-preferences", steps=1200, labeler="web", run_id="hp-web")
    assert second["mlflow_run_id"] == first["mlflow_run_id"] and second["labels_used"] == 25
    updated = {m.step: m.value for m in client.get_metric_history(first["mlflow_run_id"], "ppo_updated")}
    assert updated == {400: 0.0, 800: 0.0, 1200: 1.0}
    reward = client.get_metric_history(first["mlflow_run_id"], "ppo_reward_mean")
    assert [m.step for m in reward] == [1200] and np.isfinite(reward[0].value)


def test_fbrl_reward_is_minus_the_oracle_distance_checked_by_hand():
    """Four Rooms, goal (0.25, 0.25): from (0.25, 0.45) straight, 0.2; from (-0.3, 0.3)
    straight through the upper door, sqrt(0.55^2 + 0.05^2); from (0.25, -0.25) around the
    door corners (0, -0.2), (-0.2, 0), (0, 0.2): 2 sqrt(0.065) + 2 sqrt(0.08)."""
    from tasks.train_onpolicy import reward_function

    env = make_env("four_rooms")
    states = np.array([[0.25, 0.45], [-0.3, 0.3], [0.25, -0.25], [0.25, 0.25]])
    by_hand = -np.array([0.2, np.hypot(0.55, 0.05), 2 * np.sqrt(0.065) + 2 * np.sqrt(0.08), 0.0])

    class Ctx:  # what reward_function reads for the oracle reward
        config = RunConfig(method="fbrl")

        @staticmethod
        def make_env():
            return make_env("four_rooms")

    reward = reward_function(Ctx, 1)
    np.testing.assert_allclose(reward(states, np.array([0.25, 0.25])), by_hand, atol=1e-9)
    # and the Gymnasium view of the env pays the same for the step that lands there
    wrapped = GoalCommandEnv(env)
    wrapped.reset(seed=0, options={"state": np.array([0.25, 0.40])})
    _, r, terminated, truncated, _ = wrapped.step(3)  # N: to (0.25, 0.45)
    assert r == pytest.approx(-0.2) and not terminated and not truncated


def test_human_preferences_reward_does_not_move_with_the_learnt_distances_constant():
    """Bradley-Terry learns d only up to a constant and a scale: a model whose distances
    are all shifted by 7 (its output bias) pays the same reward, 0 at the goal itself."""
    import torch

    from gear_core.config import ProximityConfig
    from gear_core.proximity import ProximityModel

    env = make_env("four_rooms")
    model = ProximityModel(env.spec_.low, env.spec_.high, ProximityConfig(), seed=3)
    rng = np.random.default_rng(0)
    states = rng.uniform(env.spec_.low, env.spec_.high, size=(64, 2))
    goals = np.tile(env.forward_goal, (64, 1))
    before, d_before = minus_anchored_distance(model.distance)(states, goals), model.distance(states, goals)
    last = [m for m in model.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias += 7.0
    np.testing.assert_allclose(model.distance(states, goals) - d_before, 7.0, atol=1e-5)  # every d moved
    after = minus_anchored_distance(model.distance)(states, goals)
    np.testing.assert_allclose(after, before, atol=2e-3)  # the reward did not (float32 distances, divided by their spread)
    np.testing.assert_allclose(minus_anchored_distance(model.distance)(goals, goals), 0.0, atol=1e-6)
    assert np.std(after) == pytest.approx(1.0)  # unit spread over the rows scored together
    oracle = env.oracle_distance
    for shift, scale in [(0.0, 1.0), (-3.0, 1.0), (5.0, 40.0)]:  # and for any scale of d as well
        np.testing.assert_allclose(minus_anchored_distance(lambda s, g: shift + scale * oracle(s, g))(states, goals),
                                   -oracle(states, goals) / oracle(states, goals).std(), atol=1e-9)


def test_the_goal_command_env_passes_sb3s_checks_and_never_resets_the_robot():
    from stable_baselines3.common.env_checker import check_env

    env = GoalCommandEnv(make_env("four_rooms"), episode_length=5)
    check_env(env, warn=True, skip_render_check=True)
    obs, info = env.reset(seed=1, options={"state": np.array([0.4, -0.4])})
    assert info["direction"] == 0 and obs.shape == env.observation_space.shape
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(5)  # W
    assert truncated and not terminated
    where = env.env.state
    _, info = env.reset()
    assert info["direction"] == 1 and np.allclose(env.env.state, where)  # the robot stayed; the goal flipped
    assert np.allclose(env.env.goal, env.env.backward_goal)


def test_a_ppo_update_raises_the_probability_of_the_rewarded_action(tmp_path, monkeypatch):
    """One-step episodes where action 3 pays 1 and every other 0: three on-policy
    updates through SB3's PPO take its probability from about 1/9 to above 0.4, and
    leave nothing in the temporary folder (SB3's default logger makes one a call)."""
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # gettempdir() reads TMPDIR again
    env = make_env("four_rooms")
    spec = env.spec_
    config = PPOConfig(hidden=(32, 32), lr=3e-3, n_epochs=5, batch_size=64, ent_coef=0.0)
    policy = PPOGoalPolicy(spec.low, spec.high, spec.n_actions, config, seed=0)
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.5, 0.5, size=(256, 2))
    goals = np.broadcast_to(spec.forward_goal, states.shape)

    def p_rewarded() -> float:
        z = policy.logits(states, goals)
        p = np.exp(z - z.max(axis=1, keepdims=True))
        return float((p[:, 3] / p.sum(axis=1)).mean())

    before = p_rewarded()
    optimizer = None
    for k in range(3):
        actions = policy.act(states, goals, rng, temperature=1.0)
        rewards = (actions == 3).astype(float)
        ends, terminal = segment_ends(np.arange(256), np.zeros(256), np.ones(256, dtype=bool))
        data = Rollouts(states, actions, states, np.ascontiguousarray(goals), rewards, ends, terminal)
        metrics, optimizer = ppo_update(policy, optimizer, GoalCommandEnv(env), data, config, seed=k)
        assert metrics["ppo_terminal"] == 256 and np.isfinite(metrics["ppo_value_loss"])
    assert before < 0.2 and p_rewarded() > 0.4
    assert [f for f in os.listdir(tmp_path) if f.startswith("SB3-")] == []  # (torch keeps one cache folder there)


def test_ppo_updates_in_threads_side_by_side_match_one_alone_and_leave_the_global_generators():
    """A sweep on the threads runner trains PPO runs in one process: SB3 reseeds and
    draws from the process-wide generators, so two updates side by side must each give
    what it gives alone, and leave NumPy's and Python's global generators as found."""
    import random
    import threading

    import torch

    env = make_env("four_rooms")
    spec = env.spec_
    config = PPOConfig(hidden=(16, 16), n_epochs=3, batch_size=16)
    rng = np.random.default_rng(1)
    states = rng.uniform(-0.5, 0.5, size=(200, 2))
    goals = np.ascontiguousarray(np.broadcast_to(spec.forward_goal, states.shape))
    ends, terminal = segment_ends(np.arange(200) // 20, np.zeros(200), np.zeros(200, dtype=bool))
    data = Rollouts(states, rng.integers(0, 9, 200), states, goals, rng.normal(size=200), ends, terminal)

    def update(seed: int, out: dict) -> None:
        policy = PPOGoalPolicy(spec.low, spec.high, spec.n_actions, config, seed=0)
        ppo_update(policy, None, GoalCommandEnv(env), data, config, seed=seed)
        out[seed] = torch.cat([p.detach().flatten() for p in policy.net.parameters()])

    alone: dict = {}
    np.random.seed(123)
    random.seed(123)
    np_state, py_state = np.random.get_state()[1].copy(), random.getstate()
    for seed in (1, 2):
        update(seed, alone)
    assert np.array_equal(np.random.get_state()[1], np_state) and random.getstate() == py_state
    side_by_side: dict = {}
    threads = [threading.Thread(target=update, args=(seed, side_by_side)) for seed in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not torch.equal(alone[1], alone[2])  # the seeds differ, so do the updates
    assert torch.equal(side_by_side[1], alone[1]) and torch.equal(side_by_side[2], alone[2])


def test_segments_end_at_episode_and_collector_boundaries_and_only_reached_goals_are_terminal():
    episodes = np.array([0, 0, 0, 1, 1, 0, 0])
    streams = np.array([0, 0, 0, 0, 0, 1, 1])
    success = np.array([0, 0, 1, 0, 0, 1, 0], dtype=bool)  # row 5 counts only where a segment ends
    ends, terminal = segment_ends(episodes, streams, success)
    assert ends.tolist() == [False, False, True, False, True, False, True]
    assert terminal.tolist() == [False, False, True, False, False, False, False]


def test_vices_classifier_puts_a_goal_state_above_a_start_state():
    env = make_env("four_rooms")
    rng = np.random.default_rng(0)
    goal = env.forward_goal
    positives = env.sample_goal_examples(goal, 64, rng)
    assert env.is_success(positives, np.broadcast_to(goal, positives.shape)).all()
    negatives = np.concatenate([env.sample_rho0(rng, 200), rng.uniform(0.05, 0.55, size=(200, 2)) * [1, -1]])
    config = ClassifierConfig(network=NetworkConfig(hidden=(32, 32), fourier_scale=4), epochs=20)
    model = SuccessClassifier(env.spec_.low, env.spec_.high, config, seed=0)
    import torch

    torch.manual_seed(0)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    metrics = train_classifier(model, optimizer, positives, np.broadcast_to(goal, positives.shape), negatives,
                               np.broadcast_to(goal, negatives.shape), config, rng)
    assert metrics["classifier_positive_accuracy"] > 0.9 and metrics["classifier_negative_accuracy"] > 0.9
    at_goal, at_start = model.log_success(np.array([goal, env.backward_goal]), goal)
    assert at_goal > np.log(0.5) > at_start and at_goal - at_start > 2.0


def test_bad_baseline_settings_stop_before_any_work(tmp_path):
    with pytest.raises(ValueError, match=r"collect_ahead=true does not fit method 'vice'.*accepted: false"):
        build_config("four_rooms", "vice", "oracle", 2000, 0, {"collect_ahead": True})
    with pytest.raises(ValueError, match=r"unknown method 'ppo'.*fbrl"):
        build_config("four_rooms", "ppo", "oracle", 2000, 0, None)
    with pytest.raises(ValueError, match=r"PPOConfig.gamma must be in \(0, 1\], got 1.5"):
        build_config("four_rooms", "fbrl", "oracle", 2000, 0, {"ppo.gamma": 1.5})
    with pytest.raises(ValueError, match=r"--set ppo.batch_size=1 is not accepted: PPOConfig.batch_size must be an integer >= 2, got 1"):
        build_config("four_rooms", "fbrl", "oracle", 2000, 0, {"ppo.batch_size": 1})
    with pytest.raises(ValueError, match=r"PPOConfig.n_epochs must be an integer >= 1, got 2.5"):
        PPOConfig(n_epochs=2.5)
    with pytest.raises(ValueError, match=r"learner 'ppo' needs a reward"):
        register_method(Method("ppo-without-reward", "task_goal", "none", "none", learner="ppo"))
    with pytest.raises(ValueError, match=r"unknown reward 'dense'; accepted: none, proximity"):
        register_method(Method("bad-reward", "task_goal", "none", "none", learner="ppo", reward="dense"))
    with pytest.raises(ValueError, match=r"reward 'proximity' needs the distance model 'bradley_terry'"):
        register_method(Method("no-labels", "task_goal", "none", "none", learner="ppo", reward="proximity"))
    assert not list(tmp_path.iterdir())
