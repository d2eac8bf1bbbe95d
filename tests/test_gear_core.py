"""The algorithm's pure parts: numbers checked by hand or in closed form."""

import math

import numpy as np
import pytest
import torch

from gear_core.config import DensityConfig, ExplorationConfig, NetworkConfig, PolicyConfig, ProximityConfig, RunConfig
from gear_core.density import TabularDensity
from gear_core.exploration import ExplorerCarry, choose_subgoal, demonstrate, explore, ExplorationStats
from gear_core.policy import GoalPolicy, ema_update, relabel_loss, train_policy
from gear_core.proximity import ProximityModel, bradley_terry_loss, bradley_terry_prob, train_proximity
from gear_core.relabel import episode_streams, hindsight_indices, mixed_hindsight_indices, relabel_batch, remove_stationary, stream_ends
from gear_core.subgoals import sample_subgoal
from envs import env_spec, make_env


# ---- Bradley-Terry --------------------------------------------------------------------
def test_bradley_terry_probability_in_closed_form():
    d_i, d_j = torch.tensor([0.3, 2.0]), torch.tensor([1.5, 2.0])
    p = bradley_terry_prob(d_i, d_j)
    expected = math.exp(-0.3) / (math.exp(-0.3) + math.exp(-1.5))
    assert p[0].item() == pytest.approx(expected, rel=1e-6)
    assert p[1].item() == pytest.approx(0.5)
    loss = bradley_terry_loss(d_i[:1], d_j[:1], torch.tensor([1.0]))
    assert loss.item() == pytest.approx(-math.log(expected), rel=1e-6)


def test_proximity_learns_oracle_order_from_comparisons():
    env = make_env("four_rooms")
    rng = np.random.default_rng(0)
    n = 1500
    s_i, s_j = rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(-0.6, 0.6, (n, 2))
    g = np.tile(env.forward_goal, (n, 1))
    y = (env.oracle_distance(s_i, g) < env.oracle_distance(s_j, g)).astype(float)
    cfg = ProximityConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), steps=600)
    model = ProximityModel(env.spec_.low, env.spec_.high, cfg, seed=0)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    m = train_proximity(model, opt, s_i, s_j, g, y, cfg, rng)
    assert m["proximity_heldout_accuracy"] > 0.85
    assert m["proximity_labels"] == n


# ---- tabular density ----------------------------------------------------------------------
def test_tabular_density_counts_by_hand():
    # 1-d states in [0, 1) with 4 cells; one stream of 3 steps: cells 0 -> 1 -> 2 -> 3
    dens = TabularDensity(np.array([0.0]), np.array([1.0]), (4,))
    states = np.array([[0.1], [0.3], [0.6]])
    next_states = np.array([[0.3], [0.6], [0.9]])
    added = dens.add_streams(states, next_states, np.zeros(3, dtype=int), window=2)
    # window 2: (t1, t2) in {(0,0), (0,1), (1,1), (1,2), (2,2)}
    assert added == 5
    expected = {(0, 1): 1, (0, 2): 1, (1, 2): 1, (1, 3): 1, (2, 3): 1}
    for (a, b), c in expected.items():
        assert dens.count(np.array([[a / 4 + 0.01]]), np.array([[b / 4 + 0.01]]))[0] == c
    assert dens.count(np.array([[0.01]]), np.array([[0.76]]))[0] == 0  # (0, 3) beyond the window
    # a second stream adds to the same table; streams never pair across each other
    dens.add_streams(np.array([[0.1], [0.9]]), np.array([[0.3], [0.1]]), np.array([5, 6]), window=3)
    assert dens.count(np.array([[0.1]]), np.array([[0.3]]))[0] == 2
    assert dens.count(np.array([[0.1]]), np.array([[0.1]]))[0] == 0
    assert dens.total_pairs == 7


def test_density_reachable_threshold_and_roundtrip():
    dens = TabularDensity(np.array([0.0, 0.0]), np.array([1.0, 1.0]), (2, 2))
    dens.add_pairs(dens.pair_keys(np.array([[0.1, 0.1]] * 5), np.array([[0.9, 0.9]] * 5)))
    dens.add_pairs(dens.pair_keys(np.array([[0.1, 0.1]] * 2), np.array([[0.9, 0.1]] * 2)))
    cand = np.array([[0.9, 0.9], [0.9, 0.1], [0.1, 0.9]])
    np.testing.assert_array_equal(dens.reachable(np.array([0.2, 0.2]), cand, 5), [True, False, False])
    again = TabularDensity.from_arrays(dens.to_arrays())
    np.testing.assert_array_equal(again.count(np.array([0.2, 0.2]), cand), [5, 2, 0])


# ---- hindsight relabelling ------------------------------------------------------------------
def test_relabelled_goal_never_precedes_its_step_nor_leaves_its_stream():
    rng = np.random.default_rng(1)
    streams = np.repeat([3, 4, 9], [7, 1, 12])
    ends = stream_ends(streams)
    np.testing.assert_array_equal(ends[:8], [6] * 7 + [7])
    t1, t2 = hindsight_indices(ends, window=5, batch=20000, rng=rng)
    assert (t2 >= t1).all()
    assert (t2 - t1 < 5).all()
    assert (streams[t1] == streams[t2]).all()
    assert set(np.unique(t2 - t1)) == {0, 1, 2, 3, 4}


def test_relabelling_within_an_episode_never_pairs_a_step_with_a_later_episodes_goal():
    streams = np.repeat([0, 0, 1000], [6, 4, 5])
    episodes = np.repeat([7, 8, 8], [6, 4, 5])  # the round's last episode goes on in the next round's stream
    ids = episode_streams(streams, episodes)
    np.testing.assert_array_equal(ids, np.repeat([0, 1, 2], [6, 4, 5]))
    t1, t2 = hindsight_indices(stream_ends(ids), window=50, batch=20000, rng=np.random.default_rng(0))
    assert (episodes[t1] == episodes[t2]).all() and (streams[t1] == streams[t2]).all()
    assert (t2 - t1).max() == 5  # the longest run (6 rows) bounds t2, not the window
    with pytest.raises(ValueError, match="differ in length"):
        episode_streams(streams, episodes[:-1])


def test_relabel_batch_pairs_each_action_with_a_later_achieved_state():
    rng = np.random.default_rng(0)
    states = np.arange(10, dtype=float)[:, None]
    next_states = states + 1
    actions = np.arange(10) * 10
    s, g, a = relabel_batch(states, actions, next_states, stream_ends(np.zeros(10)), 4, 500, rng)
    assert (g[:, 0] >= s[:, 0] + 1).all() and (g[:, 0] <= s[:, 0] + 4).all()
    np.testing.assert_array_equal(a, s[:, 0] * 10)


def test_remove_stationary_drops_steps_that_did_not_move():
    s = np.array([[0, 0], [0, 0], [0.05, 0]])
    ns = np.array([[0, 0], [0.05, 0], [0.05, 0]])
    np.testing.assert_array_equal(remove_stationary(s, ns), [False, True, False])


def test_gcsl_policy_learns_a_deterministic_mapping():
    env = make_env("four_rooms")
    rng = np.random.default_rng(0)
    cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), updates_per_round=300, relabel_window=1)
    states = rng.uniform(-0.5, 0.5, (2000, 2))
    actions = np.where(states[:, 0] > 0, 1, 5)  # east on the right, west on the left
    next_states = states + np.where(actions[:, None] == 1, [0.05, 0], [-0.05, 0])
    pol = GoalPolicy(env.spec_.low, env.spec_.high, 9, cfg, seed=0)
    opt = torch.optim.Adam(pol.parameters(), lr=1e-3)
    m = train_policy(pol, opt, states, actions, next_states, np.arange(2000), cfg, rng)
    assert m["policy_accuracy"] > 0.95
    assert (pol.act(states[:200], next_states[:200], rng) == actions[:200]).mean() > 0.95


def test_relabel_min_gap_leaves_out_pairs_whose_goal_was_already_reached():
    """Pusher-like states (hand x, y, puck x, y), goals the puck: half the steps move the
    hand alone (action 0), half push the puck 0.1 (action 1). With relabel_window 1 each
    pair's goal is its own next state, so the hand-only pairs' goals were reached before
    the action; with relabel_min_gap they are never trained on."""
    rng = np.random.default_rng(0)
    n = 1000
    states = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-0.2, 0.2, (n, 2))], 1)
    actions = np.tile([0, 1], n // 2)
    next_states = states.copy()
    next_states[actions == 0, 0] += 0.04  # the hand moves, the puck stays
    next_states[actions == 1, 2] += 0.1  # the puck is pushed
    low, high = (-0.5, -0.5, -0.5, -0.5), (0.5, 0.5, 0.5, 0.5)
    hand_only = actions == 0

    def trained(gap):
        cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=5), updates_per_round=200,
                           batch_size=128, relabel_window=1, relabel_min_gap=gap, erase_loops=False, ema_decay=0.0,
                           blocked_weight=0.0, state_jitter=0.0)
        policy = GoalPolicy(low, high, 9, cfg, seed=0, goal_dims=(2, 3))
        out = train_policy(policy, torch.optim.Adam(policy.parameters(), lr=3e-3), states, actions, next_states,
                           np.arange(n), cfg, np.random.default_rng(1), goal_index=np.array([2, 3]))
        said = policy.act(states[hand_only], next_states[hand_only], rng)
        return out, float((said == 0).mean())

    out, hand_said_0 = trained(0.05)
    assert out["policy_pairs_reached"] == pytest.approx(0.5, abs=0.03)
    assert hand_said_0 < 0.05  # action 0 was never a target
    out, hand_said_0 = trained(0.0)
    assert "policy_pairs_reached" not in out and hand_said_0 > 0.9
    with pytest.raises(ValueError, match="relabel_min_gap must be a finite number >= 0.*got -0.1"):
        PolicyConfig(relabel_min_gap=-0.1)


# ---- sub-goal selection ---------------------------------------------------------------------
def test_sample_subgoal_never_returns_an_unreachable_candidate():
    rng = np.random.default_rng(0)
    d = np.array([0.0, 5.0, 0.1, 9.0])  # the closest candidates are not reachable
    reachable = np.array([False, True, False, True])
    picks = {sample_subgoal(d, reachable, 1.0, rng) for _ in range(500)}
    assert picks == {1, 3}


def test_sample_subgoal_follows_softmax_of_negative_distance():
    rng = np.random.default_rng(0)
    d = np.array([0.0, 1.0])
    picks = np.array([sample_subgoal(d, None, 1.0, rng) for _ in range(20000)])
    assert (picks == 0).mean() == pytest.approx(1 / (1 + math.exp(-1)), abs=0.01)


def test_sample_subgoal_returns_none_when_nothing_is_reachable():
    assert sample_subgoal(np.array([0.1, 0.2]), np.array([False, False]), 1.0, np.random.default_rng(0)) is None


class _ConstDistance:
    def distance(self, states, goals):
        return np.zeros(len(np.atleast_2d(states)))


class _NothingReachable:
    def reachable(self, state, candidates, threshold):
        return np.zeros(len(candidates), dtype=bool)


class _AlwaysNoop:
    def act(self, states, goals, rng, temperature=0.0):
        return np.zeros(len(np.atleast_2d(states)), dtype=int)


def test_exploration_falls_back_to_random_when_nothing_is_reachable():
    env = make_env("four_rooms")
    env.reset(seed=0)
    cfg = ExplorationConfig(random_steps=20, epsilon=0.0)
    stats = ExplorationStats()
    cands = np.random.default_rng(0).uniform(-0.6, 0.6, (50, 2))
    assert choose_subgoal("proximity_reachable", env.state, env.forward_goal, cands, _ConstDistance(), _NothingReachable(), 5.0,
                          cfg, np.random.default_rng(0), stats) is None
    assert stats.no_reachable == 1 and stats.candidates_reachable == 0
    # in the loop: the policy only ever says no-op, so every step that moved was random
    out, carry, st = explore(env, 200, "proximity_reachable", _AlwaysNoop(), _ConstDistance(), _NothingReachable(), 5.0, cands,
                             cfg, np.random.default_rng(0), ExplorerCarry())
    assert len(out["action"]) > 100 and out["random"].all()
    assert st.no_reachable >= 1


class _AllReachable:
    def reachable(self, state, candidates, threshold):
        return np.ones(len(candidates), dtype=bool)


def test_skip_reached_leaves_out_candidates_whose_goal_dims_are_already_reached():
    """The pusher's goals are the puck: a candidate that differs from the state in the
    hand alone would count as reached at once; with skip_reached only candidates whose
    puck lies farther than the success threshold can be chosen."""
    env = make_env("pusher")
    env.reset(seed=0)
    spec = env.spec_
    state = env.state
    rng = np.random.default_rng(0)
    hand_only = np.repeat(state[None], 30, axis=0)
    hand_only[:, :2] += rng.uniform(-0.1, 0.1, (30, 2))  # the hand elsewhere, the puck where it is
    moved = hand_only[:3].copy()
    moved[:, 2] += np.array([0.06, 0.1, 0.2])  # the puck 6, 10, 20 cm along x
    cands = np.tile(np.vstack([hand_only, moved]), (10, 1))  # 330 candidates: each draw sees the moved ones
    cfg = ExplorationConfig(n_candidates=10_000, skip_reached=True)
    picks = set()
    for seed in range(20):
        stats = ExplorationStats()
        sub = choose_subgoal("proximity_reachable", state, env.forward_goal, cands, _ConstDistance(), _AllReachable(), 5.0,
                             cfg, np.random.default_rng(seed), stats, spec.goal_index, spec.success_threshold)
        assert stats.candidates_reachable < stats.candidates_seen
        assert np.linalg.norm((sub - state)[spec.goal_index]) >= spec.success_threshold
        picks.add(round(float(sub[2] - state[2]), 2))
    assert picks <= {0.06, 0.1, 0.2} and len(picks) >= 2
    # without it, hand-only candidates dominate the draw (30 of 33)
    off = [choose_subgoal("proximity_reachable", state, env.forward_goal, cands, _ConstDistance(), _AllReachable(), 5.0,
                          ExplorationConfig(n_candidates=10_000), np.random.default_rng(seed), ExplorationStats(),
                          spec.goal_index, spec.success_threshold) for seed in range(20)]
    assert sum(np.linalg.norm((o - state)[spec.goal_index]) < spec.success_threshold for o in off) >= 12
    # every candidate already reached: nothing to command, the robot explores at random
    stats = ExplorationStats()
    assert choose_subgoal("proximity_reachable", state, env.forward_goal, hand_only, _ConstDistance(), _AllReachable(), 5.0,
                          cfg, np.random.default_rng(0), stats, spec.goal_index, spec.success_threshold) is None
    assert stats.no_reachable == 1 and stats.candidates_reachable == 0


def test_goal_when_reachable_commands_the_goal_the_density_reaches_whatever_the_proximity_says():
    """Four Rooms seed 1's trap: the backward episodes kept commanding (0.40, -0.30), a
    state 0.1 from the start, and stalled there. With goal_when_reachable a goal the
    density reaches from the robot's cell is commanded itself; from a cell it never saw
    reach the goal the candidates decide, as before."""
    spec = env_spec("four_rooms")
    goal = np.array(spec.backward_goal)
    trap = np.array([0.40, -0.30])

    class _TrapFirst:  # a learned ranking that puts the trap closest to the goal
        def distance(self, states, goals):
            return np.where(np.all(np.isclose(np.atleast_2d(states), trap), axis=1), 0.0, 5.0)

    density = TabularDensity(spec.low, spec.high, spec.density_bins)
    walk = np.array([[0.40, -0.30], [0.40, -0.30], [0.40, -0.35], [0.40, -0.40]])  # held, then S, S: to the goal
    assert density.add_streams(walk[:-1], walk[1:], np.zeros(3, dtype=int), window=5) == 6
    cands = np.vstack([np.tile(trap, (20, 1)), [[0.45, -0.35], [0.35, -0.35]]])
    on, off = ExplorationConfig(goal_when_reachable=True), ExplorationConfig(goal_when_reachable=False)
    assert density.reachable(trap, goal[None], 1.0)[0]
    for seed in range(5):
        args = ("proximity_reachable", trap, goal, cands, _TrapFirst(), density, 1.0)
        assert np.array_equal(choose_subgoal(*args, on, np.random.default_rng(seed), ExplorationStats()), goal)
        assert np.array_equal(choose_subgoal(*args, off, np.random.default_rng(seed), ExplorationStats()), trap)
    far = np.array([-0.4, 0.4])
    density.add_streams(far[None], trap[None], np.ones(1, dtype=int), window=1)  # seen to reach the trap only
    assert density.reachable(far, trap[None], 1.0)[0] and not density.reachable(far, goal[None], 1.0)[0]
    assert np.array_equal(choose_subgoal("proximity_reachable", far, goal, cands, _TrapFirst(), density, 1.0,
                                         on, np.random.default_rng(0), ExplorationStats()), trap)
    # the env's choice where the config leaves it (on for Four Rooms, off elsewhere), and a
    # config stored before the field reads back with it off (what the run did then)
    assert ExplorationConfig().goal_when_reachable is None
    assert RunConfig(env="four_rooms").exploration_for(spec.goal_when_reachable).goal_when_reachable is True
    assert RunConfig(env="pusher").exploration_for(env_spec("pusher").goal_when_reachable).goal_when_reachable is False
    assert RunConfig(exploration=off).exploration_for(True).goal_when_reachable is False
    stored = RunConfig(exploration=on).to_dict()
    assert RunConfig.from_dict(stored).exploration.goal_when_reachable is True
    del stored["exploration"]["goal_when_reachable"]
    assert RunConfig.from_dict(stored).exploration.goal_when_reachable is False
    with pytest.raises(ValueError, match="goal_when_reachable must be true, false or None .*got 'yes'"):
        ExplorationConfig(goal_when_reachable="yes")


def test_what_gear_commands_when_nothing_is_reachable():
    env = make_env("pusher")
    env.reset(seed=0)
    spec, state = env.spec_, env.state
    cands = np.repeat(state[None], 40, axis=0)
    cands[20:, 2] += 0.1  # half of them have the puck 10 cm along x
    args = (_ConstDistance(), _NothingReachable(), 5.0)
    for seed in range(10):
        pick = choose_subgoal("proximity_reachable", state, env.forward_goal, cands, *args,
                              ExplorationConfig(skip_reached=True, unreachable="proximity"), np.random.default_rng(seed),
                              ExplorationStats(), spec.goal_index, spec.success_threshold)
        assert pick[2] == pytest.approx(state[2] + 0.1)  # never one already reached
    goal = choose_subgoal("proximity_reachable", state, env.forward_goal, cands, *args,
                          ExplorationConfig(unreachable="goal"), np.random.default_rng(0), ExplorationStats())
    assert np.array_equal(goal, env.forward_goal)
    with pytest.raises(ValueError, match="unreachable must be one of random, goal, proximity, got 'wait'"):
        ExplorationConfig(unreachable="wait")


def test_exploration_alternates_goals_and_stops_trigger_random_steps():
    env = make_env("four_rooms")
    env.reset(seed=0)
    cfg = ExplorationConfig(random_steps=20, epsilon=0.0)
    n = 4 * env.spec_.episode_length
    out, carry, st = explore(env, n, "task_goal", _AlwaysNoop(), None, None, 5.0, None, cfg,
                             np.random.default_rng(0), ExplorerCarry())
    assert carry.episode == 4 and carry.direction == 0  # 4 whole episodes: F, B, F, B
    assert set(out["direction"]) <= {0, 1}
    assert st.stops >= 4  # the no-op policy "stops" after stop_window steps each time
    assert st.steps_taken == n and st.steps_stored == len(out["action"]) < n


class _AlwaysNorth:
    def act(self, states, goals, rng, temperature=0.0):
        return np.full(len(np.atleast_2d(states)), 3, dtype=int)  # N on Four Rooms


def test_a_subgoal_that_is_the_task_goal_counts_as_reached_on_the_step_that_reaches_it():
    """GCSL commands the task goal itself: one step below it, a policy that steps north
    reaches it at once, and that one command counts as reached (the share GEAR's and
    HuGE's sweeps compare)."""
    env = make_env("four_rooms")
    env.reset(seed=0, options={"state": env.forward_goal - np.array([0.0, 0.05])})
    cfg = ExplorationConfig(random_steps=20, epsilon=0.0)
    out, carry, st = explore(env, 1, "task_goal", _AlwaysNorth(), None, None, 5.0, None, cfg,
                             np.random.default_rng(0), ExplorerCarry())
    assert out["success"].tolist() == [True] and st.goals_reached == 1
    assert (st.subgoal_choices, st.subgoals_reached) == (1, 1)
    assert st.as_metrics()["fraction_subgoals_reached"] == 1.0


# ---- configuration -------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    ({"method": "sac"}, "unknown method 'sac'; accepted: gear, gear-ar, huge, gcsl"),
    ({"labeler": "crowd"}, "unknown labeler 'crowd'; accepted: oracle, web, mturk"),
    ({"steps": -5}, "steps .* must be a positive integer, got -5"),
    ({"oracle_noise": 0.9}, "oracle_noise must be in"),
])
def test_bad_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RunConfig(**kwargs)


def test_config_roundtrips_through_a_dict():
    c = RunConfig(method="huge", steps=1234, policy=PolicyConfig(updates_per_round=7), density=DensityConfig(threshold=3))
    assert RunConfig.from_dict(c.to_dict()) == c
    assert c.to_params()["policy.updates_per_round"] == "7"


def test_fourier_features_start_from_the_paper_s_spread_or_the_one_asked_and_a_bad_one_is_refused():
    spec = make_env("four_rooms").spec_

    def first_weights(std):
        net = NetworkConfig(hidden=(8,), fourier_scale=40, fourier_std=std)
        policy = GoalPolicy(spec.low, spec.high, spec.n_actions, PolicyConfig(network=net), 0)
        return next(m for m in policy.modules() if m.__class__.__name__ == "FourierFeatures").linear.weight

    paper = first_weights(None)  # 160 x 4 weights: a 2-D state and a 2-D goal
    assert paper.shape == (160, 4) and paper.std().item() == pytest.approx(0.5 / 4, rel=0.15)
    assert first_weights(2.0).std().item() == pytest.approx(2.0, rel=0.15)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match=f"NetworkConfig.fourier_std must be a finite number > 0 or None .*got {bad!r}"):
            NetworkConfig(fourier_std=bad)
    stored = RunConfig(policy=PolicyConfig(network=NetworkConfig(fourier_std=2.0))).to_dict()
    assert RunConfig.from_dict(stored).policy.network.fourier_std == 2.0
    del stored["policy"]["network"]["fourier_std"]  # a run stored before the field: the paper's spread
    assert RunConfig.from_dict(stored).policy.network.fourier_std is None


def test_relabel_loss_weighs_quicker_paths_more():
    logits = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1]]))
    actions = torch.tensor([0, 1])
    ce = np.array([-math.log(0.5), -math.log(0.1)])
    w = np.array([0.9 ** 0, 0.9 ** 10])
    assert relabel_loss(logits, actions, np.array([0, 10]), 0.9).item() == pytest.approx((w * ce).sum() / w.sum(), rel=1e-5)
    assert relabel_loss(logits, actions, np.array([0, 10]), 1.0).item() == pytest.approx(ce.mean(), rel=1e-5)


def test_ema_update_moves_towards_the_trained_weights():
    a, b = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    with torch.no_grad():
        a.weight.fill_(0.0)
        b.weight.fill_(1.0)
    ema_update(a, b, 0.9)
    assert torch.allclose(a.weight, torch.full_like(a.weight, 0.1))


# ---- input layout of the goal-conditioned networks ----------------------------------------
def test_periodic_heading_is_continuous_across_the_wrap_and_goal_heading_is_ignored():
    spec = make_env("locobot").spec_
    assert spec.periodic_dims == (2,) and spec.goal_dims == (0, 1)
    cfg = PolicyConfig()
    pol = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, seed=0, **spec.network_layout)
    plain = GoalPolicy(spec.low, spec.high, spec.n_actions, cfg, seed=0)
    s = torch.tensor([[0.5, 0.2, 0.999], [0.5, 0.2, -0.999]])
    g = torch.tensor([[1.0, 1.0, 0.3], [1.0, 1.0, -0.7]])
    with torch.no_grad():
        a, b = pol.logits(s, g)
        pa, pb = plain.logits(s, g)
    # 0.36 degrees apart: the same pose to the periodic encoding, two ends of the range to the plain one
    assert (pa - pb).abs().max() > 100 * (a - b).abs().max()
    # a goal's heading is not an input at all
    with torch.no_grad():
        g2 = g.clone()
        g2[:, 2] = torch.tensor([0.9, 0.1])
        assert torch.equal(pol.logits(s, g), pol.logits(s, g2))
    prox = ProximityModel(spec.low, spec.high, ProximityConfig(), seed=0, **spec.network_layout)
    d = prox.distance(np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1]]), np.array([[1.0, 1.0, 0.3], [1.0, 1.0, -0.8]]))
    assert d[0] == pytest.approx(d[1], rel=1e-5)


def test_four_rooms_layout_is_the_plain_encoding():
    spec = make_env("four_rooms").spec_
    assert spec.network_layout == {"periodic_dims": (), "goal_dims": ()}
    assert spec.goal_index.tolist() == [0, 1]
    net = GoalPolicy(spec.low, spec.high, spec.n_actions, PolicyConfig(), seed=0).model
    x = torch.tensor([[0.3, -0.6]])
    assert torch.equal(net.encode(x), (x - net.center) / net.half_range)


def test_episode_length_override_sets_how_long_a_goal_is_commanded():
    env = make_env("four_rooms")
    env.reset(seed=0)
    cfg = ExplorationConfig(random_steps=20, epsilon=0.0, episode_length=30)
    _, carry, _ = explore(env, 90, "task_goal", _AlwaysNoop(), None, None, 5.0, None, cfg,
                          np.random.default_rng(0), ExplorerCarry())
    assert carry.episode == 3  # 90 steps of 30-step episodes, not one and a bit of the env's 100


@pytest.mark.parametrize("kwargs, message", [
    ({"bins": (12, 0, 6)}, r"DensityConfig.bins must be positive integers .* got \(12, 0, 6\)"),
    ({"bins": (1.5, 2)}, "DensityConfig.bins must be positive integers"),
])
def test_bad_density_bins_are_a_clear_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DensityConfig(**kwargs)


def test_density_bins_override_roundtrips_and_lists_become_tuples():
    c = RunConfig(env="locobot", density=DensityConfig(bins=[12, 8, 6]))
    assert c.density.bins == (12, 8, 6)
    assert RunConfig.from_dict(c.to_dict()) == c
    assert c.to_params()["density.bins"] == "(12, 8, 6)"


class _BackAndForth:
    """Right, left, right, left...: moves every step and goes nowhere."""

    def __init__(self):
        self.t = 0

    def act(self, states, goals, rng, temperature=0.0):
        self.t += 1
        return np.full(len(np.atleast_2d(states)), 1 if self.t % 2 else 5, dtype=int)


def test_steps_that_led_to_a_stop_are_cut():
    env = make_env("four_rooms")
    assert env.spec_.action_names[1] == "E" and env.spec_.action_names[5] == "W"
    runs = {}
    for cut in (True, False):
        env.reset(seed=0, options={"state": np.array([0.3, -0.3])})
        cfg = ExplorationConfig(random_steps=0, epsilon=0.0, stop_window=10, cut_stalled=cut)
        runs[cut] = explore(env, 60, "task_goal", _BackAndForth(), None, None, 5.0, None, cfg,
                            np.random.default_rng(0), ExplorerCarry())
    (kept, _, st_cut), (full, _, st_full) = runs[True], runs[False]
    # no random steps after a stop here: a stop every 10 steps, 6 in 60
    assert st_cut.stops == st_full.stops == 6  # the cut changes what is stored, not what happens
    assert len(full["action"]) == 60  # every step moved
    # each stop drops the 9 steps before it: one step of each 10 is kept
    assert len(kept["action"]) == 60 - 9 * 6
    assert kept["step"].tolist() == [0, 10, 20, 30, 40, 50]
    assert st_cut.steps_stored == len(kept["action"]) and st_cut.steps_taken == st_full.steps_taken == 60


def test_demonstrate_stores_teleoperated_trajectories_that_alternate_goals():
    env = make_env("pusher")
    env.reset(seed=0)
    out, carry, stats = demonstrate(env, 2, ExplorerCarry(direction=0, episode=7), max_steps=1000)
    assert stats.goals_reached == 2 and (carry.direction, carry.episode) == (0, 9)
    assert sorted(set(out["episode"])) == [7, 8] and not out["random"].any()
    first = out["episode"] == 7
    assert (out["direction"][first] == 0).all() and (out["direction"][~first] == 1).all()
    assert out["success"][first][-1] and out["success"][~first][-1]
    assert np.allclose(out["state"][1:], out["next_state"][:-1])  # one unbroken stream, nothing dropped
    _, after, capped = demonstrate(env, 2, carry, max_steps=30)
    assert capped.steps_taken == 30 and capped.goals_reached == 0
    assert capped.episodes == 1 and (after.direction, after.episode) == (1, 10)  # the second never started


def test_demonstrate_with_noise_disturbs_the_operator_who_still_reaches_each_goal():
    """demo_noise (DART): a fifth of the steps random moves, stored as random and not as
    demos; the operator plans again from where each left the finger, so every trip still
    ends at its goal, only longer."""
    trips = 6
    env = make_env("pusher")
    env.reset(seed=0)
    _, _, plain_stats = demonstrate(env, trips, ExplorerCarry(), max_steps=3000)
    env.reset(seed=0)
    out, carry, stats = demonstrate(env, trips, ExplorerCarry(), max_steps=3000, noise=0.2,
                                    rng=np.random.default_rng(1))
    assert plain_stats.goals_reached == stats.goals_reached == trips and carry.episode == trips
    random_share = out["random"].mean()
    assert 0.12 < random_share < 0.28  # 0.2 of the steps taken (the random no-ops are dropped)
    assert not (out["random"] & out["teleop"]).any() and (out["random"] | out["teleop"]).all()
    assert stats.steps_taken > plain_stats.steps_taken  # the way back to the route costs steps
    for e in range(trips):  # each trip ends at its goal
        assert out["success"][out["episode"] == e][-1]
    with pytest.raises(ValueError, match="noise=0.2 needs an rng"):
        demonstrate(env, 1, ExplorerCarry(), max_steps=10, noise=0.2)


def test_a_demo_fraction_of_each_batch_starts_at_a_teleoperated_row():
    ends = stream_ends(np.repeat([0, 1], [500, 500]))
    demo = np.arange(490, 510)  # across the stream boundary
    rng = np.random.default_rng(0)
    t1, t2 = mixed_hindsight_indices(ends, 40, 200, rng, demo, 0.25)
    assert len(t1) == 200 and np.isin(t1, demo).sum() >= 50 and np.isin(t1[:50], demo).all()
    assert ((t2 >= t1) & (t2 <= ends[t1]) & (t2 - t1 < 40)).all()  # windows stay inside their streams
    t1, _ = mixed_hindsight_indices(ends, 40, 200, rng, np.zeros(0, dtype=np.int64), 0.25)
    assert len(t1) == 200  # no demos: the whole batch uniform
    with pytest.raises(ValueError, match="demo_fraction must be in"):
        PolicyConfig(demo_fraction=1.0)


def test_wilson_interval_in_closed_form():
    from gear_core.evaluation import wilson_interval

    # 9 of 10: centre (0.9 + z^2/20) / (1 + z^2/10), half-width z sqrt(0.009 + z^2/400) / (1 + z^2/10)
    low, high = wilson_interval(9, 10)
    assert abs(low - 0.5958) < 1e-4 and abs(high - 0.9821) < 1e-4
    assert wilson_interval(10, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    low, high = wilson_interval(50, 100)  # 100 episodes: about +-0.1 at 0.5
    assert high - 0.5 == pytest.approx(0.5 - low) and 0.09 < high - 0.5 < 0.1
    for bad in [(11, 10), (-1, 10), (0, 0)]:
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def test_an_evaluation_runs_batches_until_its_interval_is_narrow_enough():
    """Batches of 10 until the 95% interval is +-0.1 or 100 episodes: the stop is the
    first batch boundary where the closed-form interval is narrow enough."""
    from envs import make_env
    from gear_core.evaluation import evaluate_to_precision, wilson_interval

    class StandStill:  # the no-op: an episode succeeds only if it starts within 0.05 of the goal
        def act(self, states, goals, rng, temperature=0.0):
            return np.zeros(len(states), dtype=np.int64)

    def stops(goal):
        result = evaluate_to_precision(lambda: make_env("four_rooms"), StandStill(), 10, 100, 0.1,
                                       np.random.default_rng(0), goal=np.array(goal))
        n = len(result.success)
        widths = {k: np.subtract(*wilson_interval(int(result.success[:k].sum()), k)[::-1]) / 2 for k in range(10, n + 1, 10)}
        assert all(widths[k] > 0.1 for k in widths if k < n)  # it did not stop early
        assert n == 100 or widths[n] <= 0.1  # and stopped at the first boundary it could
        assert len(result.trajectories) == n and n % 10 == 0
        return n, result.success_rate

    assert stops((0.4, -0.4)) == (20, 1.0)  # 10 of 10: [0.72, 1] is +-0.14; 20 of 20: [0.84, 1]
    assert stops((-0.4, 0.4)) == (20, 0.0)  # never: the same width from below
    n, rate = stops((0.4, -0.35))  # the goal at rho_0's edge: about half the starts are on it
    assert n == 100 and 0.3 < rate < 0.7
    with pytest.raises(ValueError, match="batch"):
        evaluate_to_precision(lambda: make_env("four_rooms"), StandStill(), 20, 10, 0.1, np.random.default_rng(0))




def test_ranked_queries_ask_about_the_states_the_model_ranks_closest():
    from gear_core.queries import random_pairs, ranked_pairs

    rng = np.random.default_rng(0)
    d = rng.permutation(1000).astype(float)  # state k is the (d[k] + 1)-th closest
    top = set(np.flatnonzero(d < 100))
    i, j = ranked_pairs(d, 41, 0.1, rng)
    assert len(i) == len(j) == 41 and (i != j).all()
    assert set(i) <= top  # every pair has one of the 10% the model ranks closest
    assert set(j[:21]) <= top  # the first half orders them among themselves
    assert len(set(j[21:]) - top) >= 15  # the rest sets them against the whole pool (90% lie outside)
    i, j = ranked_pairs(np.array([3.0, 1.0, 2.0]), 6, 0.1, rng)  # a top set of at least 2
    assert set(i) <= {1, 2} and (i != j).all()
    i, j = random_pairs(5, 200, rng)
    assert (i != j).all() and set(i) == set(range(5))
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="top_fraction"):
            ranked_pairs(d, 4, bad, rng)
    with pytest.raises(ValueError, match="two states"):
        ranked_pairs(np.zeros(1), 4, 0.5, rng)


def test_a_run_asks_at_most_the_env_s_label_budget_unless_its_config_says_otherwise():
    from envs import env_spec
    from gear_core.config import RunConfig

    assert env_spec("four_rooms").label_budget == 300 and env_spec("locobot").label_budget == 1000
    assert env_spec("pusher").label_budget == 0 and env_spec("pusher").labels_per_round == 100
    assert env_spec("four_rooms").labels_per_round == 25 and env_spec("locobot").labels_per_round == 40
    assert env_spec("locobot").label_queries == "ranked" and env_spec("four_rooms").label_queries == "random"
    assert RunConfig().label_queries is None and RunConfig().queries("ranked") == "ranked"
    assert RunConfig(label_queries="random").queries("ranked") == "random"
    assert RunConfig().labels_per_round is None and RunConfig().max_labels is None
    assert RunConfig().labels_each_round(25) == 25 and RunConfig(labels_per_round=0).labels_each_round(25) == 0
    assert RunConfig().label_cap(300) == 300 and RunConfig().label_cap(0) == 0  # the env's
    assert RunConfig(max_labels=0).label_cap(300) == 0  # no cap, as stored runs say it
    assert RunConfig(max_labels=2000).label_cap(300) == 2000
    stored = RunConfig(labels_per_round=100, max_labels=0).to_dict()  # a run stored before: 100 a round, no cap
    assert RunConfig.from_dict(stored).label_cap(300) == 0 and RunConfig.from_dict(stored).labels_per_round == 100
    # a LoCoBot run stored before its schedule changed (no label_schedule field, its count, cap
    # and queries left to the env) resumes asking what it asked: 100 a round, no cap, uniform pairs
    before = RunConfig(env="locobot").to_dict() | {"label_queries": "random"}
    del before["label_schedule"]
    old = RunConfig.from_dict(before)
    assert (old.labels_in_round(30, 40), old.label_cap(1000), old.queries("ranked")) == (100, 0, "random")
    new = RunConfig.from_dict(RunConfig(env="locobot").to_dict())  # a run stored now keeps the env's
    assert (new.labels_in_round(30, 40), new.label_cap(1000), new.queries("ranked")) == (40, 1000, "ranked")
    with pytest.raises(ValueError, match="max_labels must be >= 0"):
        RunConfig(max_labels=-1)
    with pytest.raises(ValueError, match="labels_per_round and max_labels must be >= 0"):
        RunConfig(labels_per_round=-5)


def test_a_label_schedule_asks_each_stretch_s_count_for_its_rounds_and_none_after():
    from gear_core.config import RunConfig, label_stretches

    c = RunConfig(env="locobot", label_schedule="100x5, 20x25")
    assert label_stretches(c.label_schedule) == ((100, 5), (20, 25))
    asked = [c.labels_in_round(r, 100) for r in range(40)]
    assert asked == [100] * 5 + [20] * 25 + [0] * 10 and sum(asked) == 1000
    assert RunConfig(labels_per_round=40).labels_in_round(39, 100) == 40  # no schedule: every round the same
    assert RunConfig().labels_in_round(7, 25) == 25  # nor a count: the env's
    assert RunConfig.from_dict(c.to_dict()).labels_in_round(29, 100) == 20
    for bad in ("100", "100x", "x5", "100x0", "-1x5", "100x5;20x2", "2²x5"):
        with pytest.raises(ValueError, match="is not COUNTxROUNDS; accepted: stretches such as '100x5,20x25'"):
            RunConfig(label_schedule=bad)
    with pytest.raises(ValueError, match="label_schedule='100x5' and labels_per_round=40 both set"):
        RunConfig(label_schedule="100x5", labels_per_round=40)
