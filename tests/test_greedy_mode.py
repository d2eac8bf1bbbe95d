"""Issue 15: the policy's mode. Steps that did not move the robot are stored, kept out of
the hindsight relabelling, and train the policy that those moves go nowhere; a policy
whose most likely action is a blocked move is detected and trained away."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs import make_env
from gear_core.config import ExplorationConfig, NetworkConfig, PolicyConfig
from gear_core.exploration import ExplorerCarry, explore
from gear_core.networks import as_tensor
from gear_core.policy import GoalPolicy, blocked_loss, blocked_mode_rate, split_blocked, train_policy

WEST = 5  # Four Rooms: action 5 is W
WALL_START = np.array([0.3, -0.5])  # bottom-right room; W runs into the wall x=0, y in [-0.6, -0.4]


class _PushWest:
    """A policy that only knows one move, W: from WALL_START it reaches the wall and pushes
    into it for ever."""

    def act(self, states, goals, rng, temperature=0.0):
        return np.full(len(np.atleast_2d(states)), WEST, dtype=int)


def _explore_against_the_wall(keep_blocked: bool, n: int = 400):
    """The W-pushing policy from WALL_START, 5 random steps after each stop."""
    env = make_env("four_rooms")
    env.reset(seed=0, options={"state": WALL_START})
    cfg = ExplorationConfig(random_steps=5, epsilon=0.0, stop_window=10, keep_blocked=keep_blocked)
    return explore(env, n, "task_goal", _PushWest(), None, None, 5.0, None, cfg, np.random.default_rng(0), ExplorerCarry())


def test_blocked_steps_are_stored_and_recognised_by_their_state():
    kept, _, st_kept = _explore_against_the_wall(True)
    dropped, _, st_dropped = _explore_against_the_wall(False)
    moved, blocked = split_blocked(kept["state"], kept["next_state"])
    assert st_kept.steps_blocked == len(blocked) > 50  # the push into the wall, every time it stops there
    assert (kept["action"][blocked][~kept["random"][blocked]] == WEST).all()
    # at the wall x = 0 (or, once random steps took it through the door, the arena's west edge)
    assert np.isin(kept["state"][blocked][~kept["random"][blocked], 0].round(6), [0.05, -0.6]).all()
    # what moved is stored exactly as without them (the same steps were taken: same rng)
    assert st_kept.steps_taken == st_dropped.steps_taken
    np.testing.assert_array_equal(kept["state"][moved], dropped["state"])
    np.testing.assert_array_equal(kept["action"][moved], dropped["action"])
    assert st_dropped.steps_blocked == 0 and len(split_blocked(dropped["state"], dropped["next_state"])[1]) == 0
    assert st_kept.as_metrics()["fraction_steps_blocked"] == pytest.approx(len(blocked) / st_kept.steps_taken)


def test_blocked_loss_is_minus_log_one_minus_the_blocked_probability():
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    actions = torch.tensor([0, 2])
    p = torch.softmax(logits, -1)[torch.arange(2), actions]
    assert blocked_loss(logits, actions).item() == pytest.approx((-torch.log1p(-p)).mean().item(), rel=1e-6)


def _always_west_policy(seed: int = 0) -> GoalPolicy:
    """A tiny policy pretrained to say W whatever the state and goal."""
    cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10))
    torch.manual_seed(seed)
    policy = GoalPolicy((-0.6, -0.6), (0.6, 0.6), 9, cfg, seed=seed)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    rng = np.random.default_rng(seed)
    for _ in range(150):
        s = torch.as_tensor(rng.uniform(-0.6, 0.6, (256, 2)), dtype=torch.float32)
        g = torch.as_tensor(rng.uniform(-0.6, 0.6, (256, 2)), dtype=torch.float32)
        loss = torch.nn.functional.cross_entropy(policy.logits(s, g), torch.full((256,), WEST))
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    return policy, opt


def _greedy_stays_stuck(policy, goal) -> bool:
    env = make_env("four_rooms")
    env.reset(seed=0, options={"state": np.array([0.05, -0.5]), "goal": goal})
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = env.state.copy()
        env.step(int(policy.act(s, goal, rng, temperature=0.0)[0]))
    return bool(np.allclose(env.state, s))  # the last greedy step went nowhere


@pytest.mark.parametrize("blocked_weight", [1.0, 0.0])
def test_a_policy_that_only_knows_blocked_moves_is_detected_and_trained_away(blocked_weight):
    """The tiny maze: Four Rooms' bottom-right room, a policy pretrained to say W for
    every state and goal. It walks W into the wall x = 0 and pushes there (10% random
    steps, no random escapes after a stop): the data holds the walk and the pushes. The
    greedy policy is stuck at the wall for goals it has seen (east of it): the detector
    says so, and the blocked-move term trains it away."""
    env = make_env("four_rooms")
    env.reset(seed=0, options={"state": WALL_START})
    cfg = ExplorationConfig(random_steps=0, epsilon=0.1, stop_window=10, keep_blocked=True)
    out, _, _ = explore(env, 600, "task_goal", _PushWest(), None, None, 5.0, None, cfg, np.random.default_rng(0),
                        ExplorerCarry())
    moved, blocked = split_blocked(out["state"], out["next_state"])
    goals = out["next_state"][moved]
    west = blocked[out["action"][blocked] == WEST]  # the pushes into the wall (the rest: random no-ops)
    policy, opt = _always_west_policy()
    rng = np.random.default_rng(1)
    g = goals[rng.integers(0, len(goals), len(west))]
    seen = [np.array([0.3, -0.5]), np.array([0.2, -0.55]), np.array([0.1, -0.6])]  # states of the data
    # detected: at every blocked state the greedy policy's choice is the move that went nowhere
    assert len(west) > 100 and blocked_mode_rate(policy, out["state"][west], out["action"][west], g) == 1.0
    assert all(_greedy_stays_stuck(policy, goal) for goal in seen)
    cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), updates_per_round=300,
                       batch_size=128, relabel_window=20, relabel_discount=1.0, blocked_weight=blocked_weight,
                       erase_loops=False)
    metrics = train_policy(policy, opt, out["state"][moved], out["action"][moved], goals,
                           np.zeros(len(moved), dtype=np.int64), cfg, np.random.default_rng(2),
                           blocked_states=out["state"][blocked], blocked_actions=out["action"][blocked])
    rate = blocked_mode_rate(policy, out["state"][west], out["action"][west], g)
    assert metrics["policy_blocked_is_mode"] == pytest.approx(
        blocked_mode_rate(policy, out["state"][blocked], out["action"][blocked],
                          goals[rng.integers(0, len(goals), len(blocked))]), abs=0.15)  # the run's metric says it
    if blocked_weight > 0:  # trained away: for no goal is the blocked move the mode any more
        assert rate < 0.05 and metrics["policy_blocked_prob"] < 0.05
        assert not any(_greedy_stays_stuck(policy, goal) for goal in seen)
    # without the term (blocked_weight 0) the blocked-move metric is still measured (above);
    # whether relabelling alone trains the push away depends on the data: on Four Rooms v0
    # (gaps at the arena's edge) it left the policy stuck (rate > 0.2), on v1 the 32 moved
    # steps of this maze are enough (rate 0.0)


def test_blocked_weight_is_validated():
    for bad in (-1.0, float("nan"), "3", True):
        with pytest.raises(ValueError, match=r"blocked_weight must be a finite number >= 0 or None \(the env's\), got"):
            PolicyConfig(blocked_weight=bad)
    from envs import env_spec
    from gear_core.config import RunConfig

    # None (the default) is the env's weight; a number set is the run's
    assert PolicyConfig().blocked_weight is None
    assert RunConfig(env="four_rooms").policy_blocked_weight(env_spec("four_rooms").blocked_weight) == 3.0
    assert RunConfig(env="pusher").policy_blocked_weight(env_spec("pusher").blocked_weight) == 1.0
    assert RunConfig(policy=PolicyConfig(blocked_weight=0.5)).policy_blocked_weight(3.0) == 0.5
    stored = RunConfig(policy=PolicyConfig(blocked_weight=2.0)).to_dict()
    assert RunConfig.from_dict(stored).policy.blocked_weight == 2.0
    with pytest.raises(ValueError, match="blocked_batch_size"):
        PolicyConfig(blocked_batch_size=0)


# ---- loop-erased relabelling ---------------------------------------------------------------
def test_next_revisits_and_erase_loops_follow_a_stream_back_to_the_same_state():
    from gear_core.relabel import erase_loops, next_revisits

    s = np.array([[0.3, -0.3], [0.25, -0.3], [0.3, -0.3], [0.35, -0.3], [0.3, -0.3], [0.25, -0.3]])
    streams = np.array([0, 0, 0, 0, 1, 1])
    r = next_revisits(s + 1e-9 * np.arange(6)[:, None], streams)  # equal to 6 decimals counts as equal
    np.testing.assert_array_equal(r, [2, -1, -1, -1, -1, -1])  # no link from one stream to another
    # t1 = 0 with t2 = 3: the robot came back to s[0] at row 2: the pair starts there; t2 = 1: no
    np.testing.assert_array_equal(erase_loops(np.array([0, 0, 1, 4]), np.array([3, 1, 3, 5]), r), [2, 0, 1, 4])


def _detour_stream(repeats: int = 40):
    """From A the robot goes W to B and back E to A twice, then E to G, then W back to A:
    the data's way from A to G is E, but most of its (A, G) pairs start with a W."""
    a, b, g = np.array([0.3, -0.3]), np.array([0.25, -0.3]), np.array([0.35, -0.3])
    loop = [(a, 5, b), (b, 1, a), (a, 5, b), (b, 1, a), (a, 1, g), (g, 5, a)]
    steps = loop * repeats
    return (np.array([x[0] for x in steps]), np.array([x[1] for x in steps]), np.array([x[2] for x in steps]), a, g)


@pytest.mark.parametrize("erase", [True, False])
def test_loop_erased_relabelling_takes_the_way_out_of_a_detour(erase):
    states, actions, next_states, a, g = _detour_stream()
    cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), updates_per_round=300,
                       batch_size=128, relabel_window=5, relabel_discount=1.0, erase_loops=erase, lr=3e-3)
    torch.manual_seed(0)
    policy = GoalPolicy((-0.6, -0.6), (0.6, 0.6), 9, cfg, seed=0)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    metrics = train_policy(policy, opt, states, actions, next_states, np.zeros(len(actions), dtype=np.int64), cfg,
                           np.random.default_rng(0))
    greedy = int(policy.act(a, g, np.random.default_rng(0), temperature=0.0)[0])
    if erase:  # the pairs that went round the loop start at its last visit of A: E
        assert greedy == 1 and metrics["policy_loops_erased"] > 0.2
    else:  # plain hindsight: W, into a loop that a greedy policy never leaves
        assert greedy == 5 and "policy_loops_erased" not in metrics


def test_four_rooms_moves_many_at_once_as_one_at_a_time():
    from envs.four_rooms import ACTION_DELTAS, move, moves

    rng = np.random.default_rng(3)
    grid = np.round(rng.uniform(-0.6, 0.6, (1500, 2)) / 0.05) * 0.05  # on the grid: walls and door corners met exactly
    pos = np.concatenate([grid, rng.uniform(-0.6, 0.6, (1500, 2))])
    act = rng.integers(0, 9, len(pos))
    one_by_one = np.array([move(p, ACTION_DELTAS[a]) for p, a in zip(pos, act)])
    np.testing.assert_array_equal(moves(pos, ACTION_DELTAS[act]), one_by_one)
    assert (np.abs(one_by_one - pos).sum(1) < 1e-12).sum() > 100  # blocked moves are among them


def test_a_jittered_state_is_kept_only_where_the_stored_move_means_the_same():
    """Four Rooms' check, by hand: across the wall y = 0 (top-right room above, bottom-right
    below), no; on the same side, yes; past a door's corner, where the stored W now runs
    into the wall x = 0, no; at the arena's edge, where E is clipped shorter, no."""
    from envs import jitter_checks

    keeps, nowhere, _ = jitter_checks("four_rooms")
    N, W, E = 3, 5, 1
    cases = [  # (stored state, action, jittered state, kept)
        ((0.20, -0.05), E, (0.20, 0.01), False),   # the jitter crosses the wall y = 0
        ((0.20, -0.05), E, (0.21, -0.01), True),   # below it still, E moves 0.05 from both
        ((0.05, 0.20), W, (0.03, 0.19), False),    # the door corner: W through the door, below it W is blocked
        ((0.05, 0.25), W, (0.03, 0.27), True),     # in the door: W goes through from both
        ((0.55, -0.30), E, (0.58, -0.30), False),  # E to the arena's edge moves 0.05, from 0.58 only 0.02
        ((-0.30, -0.05), N, (-0.32, 0.02), True),  # through the door between the two left rooms: no wall between
    ]
    states, actions, jittered, expected = (np.array([c[k] for c in cases]) for k in range(4))
    np.testing.assert_array_equal(keeps(states, actions, jittered), expected.astype(bool))
    assert jitter_checks("pusher") == (None, None, None)  # envs without state jitter keep every state
    # the moves that go nowhere: W below the door's corner, N into the wall y = 0, the no-op
    np.testing.assert_array_equal(nowhere(np.array([[0.03, -0.41], [0.03, -0.39], [0.2, -0.03], [0.2, -0.3]]),
                                          np.array([W, W, N, 0])), [True, False, True, True])


def test_policy_training_trains_refused_jitter_at_the_stored_state():
    """The check sees each batch's stored states and their jittered copies (within the
    jitter), and the share of jittered states kept is the share it accepted."""
    rng = np.random.default_rng(0)
    states = np.round(rng.uniform(-0.6, 0.6, (400, 2)) / 0.05) * 0.05
    actions = rng.integers(1, 9, 400)
    next_states = states + 0.05
    streams = np.zeros(400, dtype=np.int64)
    cfg = PolicyConfig(network=NetworkConfig(hidden=(32, 32), fourier_scale=10), updates_per_round=20,
                       batch_size=64, state_jitter=0.05, blocked_weight=0.0, erase_loops=False)
    seen = []

    def east_half(s, a, j):
        seen.append((s.copy(), j.copy()))
        return s[:, 0] > 0.0

    policy = GoalPolicy((-0.6, -0.6), (0.6, 0.6), 9, cfg, seed=0)
    out = train_policy(policy, torch.optim.Adam(policy.parameters()), states, actions, next_states, streams, cfg,
                       np.random.default_rng(1), jitter_keeps=east_half)
    share = np.mean([(s[:, 0] > 0).mean() for s, _ in seen])
    assert len(seen) == 20 and out["policy_jitter_kept"] == pytest.approx(share)
    assert all(np.abs(j - s).max() <= 0.05 for s, j in seen)


def _recording_check():
    """A jitter check that keeps every jittered state and records how far each moved."""
    seen = []

    def record(s, a, j):
        seen.append(j - s)
        return np.ones(len(s), dtype=bool)

    return seen, record


@pytest.mark.parametrize("jitter_index", [None, np.array([2])])
def test_the_jitter_moves_only_the_dimensions_it_is_given(jitter_index):
    """LoCoBot's jitter turns the heading alone (``EnvSpec.jitter_dims``): the check sees
    jittered states whose place is the stored one, each heading within the jitter; without
    an index every dimension moves."""
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.5, 0.5, (300, 3))
    cfg = PolicyConfig(network=NetworkConfig(hidden=(16,), fourier_scale=4), updates_per_round=5, batch_size=32,
                       state_jitter=1.0 / 12.0, blocked_weight=0.0, erase_loops=False)
    seen, record = _recording_check()

    policy = GoalPolicy((-1, -1, -1), (1, 1, 1), 4, cfg, seed=0, periodic_dims=(2,))
    train_policy(policy, torch.optim.Adam(policy.parameters()), states, rng.integers(0, 4, 300), states + 0.01,
                 np.zeros(300, dtype=np.int64), cfg, np.random.default_rng(1), jitter_keeps=record,
                 jitter_index=jitter_index)
    moved = np.abs(np.concatenate(seen))
    assert len(seen) == 5 and moved.max() <= 1.0 / 12.0
    still = (moved == 0).all(axis=0)
    assert still.tolist() == ([False, False, False] if jitter_index is None else [True, True, False])


def test_tied_dimensions_move_by_the_same_jitter():
    """The pusher's puck moves by the hand's jitter (``EnvSpec.jitter_with``), so a jittered
    state keeps the finger's place against the puck."""
    from envs import env_spec

    source = env_spec("pusher").jitter_source
    assert source.tolist() == [0, 1, 0, 1]
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.3, 0.3, (200, 4))
    cfg = PolicyConfig(network=NetworkConfig(hidden=(16,), fourier_scale=4), updates_per_round=4, batch_size=32,
                       state_jitter=0.01, blocked_weight=0.0, erase_loops=False)
    seen, record = _recording_check()

    policy = GoalPolicy((-1,) * 4, (1,) * 4, 9, cfg, seed=0)
    train_policy(policy, torch.optim.Adam(policy.parameters()), states, rng.integers(0, 9, 200), states + 0.01,
                 np.zeros(200, dtype=np.int64), cfg, np.random.default_rng(1), jitter_keeps=record,
                 jitter_source=source)
    moved = np.concatenate(seen)
    np.testing.assert_allclose(moved[:, 2:], moved[:, :2], atol=1e-12)
    assert np.abs(moved).max() <= 0.01 + 1e-12 and np.abs(moved[:, 0] - moved[:, 1]).max() > 0.005


def test_a_jitter_fraction_leaves_the_rest_of_the_batch_at_its_stored_states():
    """``policy.jitter_fraction`` 0.25: about a quarter of each batch's states move (on 10
    batches of 200, the share within 0.05 of it), the others are trained where they were
    stored, and unchecked."""
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.5, 0.5, (400, 2))
    actions, streams = rng.integers(0, 4, 400), np.zeros(400, dtype=np.int64)
    base = dict(network=NetworkConfig(hidden=(16,), fourier_scale=4), updates_per_round=10, batch_size=200,
                state_jitter=0.05, blocked_weight=0.0, erase_loops=False)
    seen, record = _recording_check()

    def trained(cfg, keeps):
        policy = GoalPolicy((-1, -1), (1, 1), 4, cfg, seed=0)
        return train_policy(policy, torch.optim.Adam(policy.parameters()), states, actions, states + 0.01, streams,
                            cfg, np.random.default_rng(1), jitter_keeps=keeps)

    out = trained(PolicyConfig(**base, jitter_fraction=0.25), record)
    moved = (np.abs(np.concatenate(seen)) > 0).any(axis=1)
    assert abs(moved.mean() - 0.25) < 0.05 and out["policy_jitter_kept"] == 1.0
    # the kept share counts the jittered pairs alone: a check refusing every one reads 0, not 0.75
    out = trained(PolicyConfig(**base, jitter_fraction=0.25), lambda s, a, j: np.zeros(len(s), dtype=bool))
    assert out["policy_jitter_kept"] == 0.0
    for bad in (0.0, 1.5, float("nan"), "half"):
        with pytest.raises(ValueError, match=r"jitter_fraction must be a number in \(0, 1\]"):
            PolicyConfig(jitter_fraction=bad)


def test_the_jitter_starts_at_the_round_that_has_collected_jitter_from_step_steps():
    """``policy.jitter_from_step`` 25,000 on LoCoBot (1,000 warm-up steps, 1,000 a round):
    rounds 0-23 (1k-24k steps) train unjittered, round 24 (25k) on with the policy's
    jitter; with two collectors (2,000 steps a round) from round 12; bad values name what
    is accepted."""
    from gear_core.config import RunConfig

    cfg = RunConfig(env="locobot", policy=PolicyConfig(state_jitter=0.08, jitter_from_step=25000))
    assert [cfg.policy_state_jitter_in_round(0.0, r) for r in (0, 23, 24, 40)] == [0.0, 0.0, 0.08, 0.08]
    two = RunConfig(env="locobot", collectors=2, policy=PolicyConfig(state_jitter=0.08, jitter_from_step=25000))
    assert [two.policy_state_jitter_in_round(0.0, r) for r in (11, 12)] == [0.0, 0.08]
    # left to the env (None) the env's jitter starts at the same round; 0 is from the first round
    env = RunConfig(env="four_rooms", policy=PolicyConfig(jitter_from_step=3000))
    assert [env.policy_state_jitter_in_round(0.05, r) for r in (1, 2)] == [0.0, 0.05]
    assert RunConfig(env="four_rooms").policy_state_jitter_in_round(0.05, 0) == 0.05
    for bad in (-1, 2.5, True, "25k"):
        with pytest.raises(ValueError, match="jitter_from_step must be a whole number of env steps >= 0"):
            PolicyConfig(jitter_from_step=bad)


def test_env_spec_jitter_dims_are_checked_and_locobot_turns_the_heading_alone():
    from envs import env_spec
    from envs.base import EnvSpec

    assert env_spec("locobot").jitter_index.tolist() == [2]
    assert env_spec("four_rooms").jitter_index.tolist() == [0, 1]
    assert env_spec("four_rooms").jitter_source.tolist() == [0, 1]
    with pytest.raises(ValueError, match=r"jitter_dims \(3,\) must index the 2 state dims"):
        EnvSpec(name="x", state_low=(0, 0), state_high=(1, 1), n_actions=2, episode_length=5, eval_horizon=15,
                success_threshold=0.1, stop_threshold=0.1, density_bins=(2, 2), forward_goal=(1, 1),
                backward_goal=(0, 0), jitter_dims=(3,))


def _walk_west_through_the_corner():
    """A stream along the row y = -0.40 from x = 0.30 to -0.20, W every step: on the grid it
    passes exactly through the lower corner of the door in the wall x = 0 (a hair below
    that row the same W runs into the wall)."""
    xs = np.round(np.arange(0.30, -0.2001, -0.05), 6)
    states = np.stack([xs[:-1], np.full(len(xs) - 1, -0.40)], 1)
    next_states = np.stack([xs[1:], np.full(len(xs) - 1, -0.40)], 1)
    reps = 20
    return (np.tile(states, (reps, 1)), np.full(len(states) * reps, WEST), np.tile(next_states, (reps, 1)),
            np.repeat(np.arange(reps), len(states)))


def _train_jittered(stream, relabel_window: int, **hooks):
    """A small policy trained on ``stream`` (states, actions, next states, stream ids) with
    +-0.05 jitter and the given jitter hooks: (policy, train_policy's metrics)."""
    states, actions, next_states, streams = stream
    cfg = PolicyConfig(network=NetworkConfig(hidden=(64, 64), fourier_scale=10), updates_per_round=400,
                       batch_size=128, relabel_window=relabel_window, state_jitter=0.05, blocked_weight=1.0,
                       erase_loops=False, ema_decay=0.0)
    torch.manual_seed(0)
    policy = GoalPolicy((-0.6, -0.6), (0.6, 0.6), 9, cfg, seed=0)
    out = train_policy(policy, torch.optim.Adam(policy.parameters(), lr=3e-3), states, actions, next_states,
                       streams, cfg, np.random.default_rng(0), **hooks)
    return policy, out


@pytest.mark.parametrize("with_nowhere", [True, False])
def test_a_stored_move_that_goes_nowhere_from_its_jittered_state_is_trained_away_there(with_nowhere):
    from envs import jitter_checks

    keeps, nowhere, _ = jitter_checks("four_rooms")
    policy, out = _train_jittered(_walk_west_through_the_corner(), 20, jitter_keeps=keeps,
                                  goes_nowhere=nowhere if with_nowhere else None)
    below = np.array([[0.03, -0.415], [0.02, -0.42], [0.04, -0.41]])  # W goes nowhere from here
    on_row = np.array([[0.20, -0.40], [0.15, -0.40]])  # W moves on from here
    goal = np.array([-0.2, -0.4])
    with torch.no_grad():
        p_below = torch.softmax(policy.logits(as_tensor(below), as_tensor(np.tile(goal, (3, 1)))), -1)[:, WEST]
        p_row = torch.softmax(policy.logits(as_tensor(on_row), as_tensor(np.tile(goal, (2, 1)))), -1)[:, WEST]
    assert p_row.min() > 0.9  # the stored way is learnt either way
    if with_nowhere:
        assert out["policy_jitter_nowhere"] > 0.0 and p_below.max() < 0.5
    else:
        assert "policy_jitter_nowhere" not in out and p_below.min() > 0.8


def test_a_slide_from_a_jittered_state_is_named_by_the_move_it_makes():
    """Four Rooms' slides, by hand: beside the wall x = 0 above the door the stored SW from
    (0.05, -0.15) slides S from a state a hair off the wall, and ends 0.01 from the stored
    end: trained as S. The same move from both, a move into the wall, a jitter across a
    wall, and a slide ending farther off than the jitter: none."""
    from envs import jitter_checks

    *_, slid = jitter_checks("four_rooms")
    N, W, E, NE, NW, SW, S = 3, 5, 1, 2, 4, 6, 7
    cases = [  # (stored state, action, jittered state, the move made there or -1)
        ((0.05, -0.15), SW, (0.01, -0.16), S),     # W is blocked by the wall x = 0: S
        ((0.05, -0.15), NW, (0.01, -0.14), -1),    # NW slides N from both
        ((0.05, -0.25), W, (0.01, -0.24), -1),     # in the door: W from both
        ((0.05, -0.20), W, (0.01, -0.19), -1),     # into the wall: goes nowhere
        ((-0.02, -0.25), NE, (-0.02, -0.24), -1),  # NE from both (through the door)
        ((-0.05, -0.25), NE, (-0.02, -0.205), E),  # NE slides E through the door, 0.03 off the stored end
        ((0.20, -0.05), NE, (0.20, 0.01), -1),     # the jitter crosses the wall y = 0
        ((0.04, -0.15), SW, (0.04, -0.14), -1),    # slides S, ending 0.04 off; the jitter was 0.01
    ]
    states, actions, jittered, expected = (np.array([c[k] for c in cases]) for k in range(4))
    np.testing.assert_array_equal(slid(states, actions, jittered), expected)


def _walk_south_west_past_the_wall():
    """A stream SW from (0.05, -0.15) to the door in the wall x = 0 and W through it to
    (-0.20, -0.25): from a state a hair off the wall the stored SW slides S."""
    states = np.array([[0.05, -0.15], [0.0, -0.20], [-0.05, -0.25], [-0.10, -0.25], [-0.15, -0.25]])
    actions = np.array([6, 6, 5, 5, 5])
    next_states = np.array([[0.0, -0.20], [-0.05, -0.25], [-0.10, -0.25], [-0.15, -0.25], [-0.20, -0.25]])
    reps = 40
    return (np.tile(states, (reps, 1)), np.tile(actions, reps), np.tile(next_states, (reps, 1)),
            np.repeat(np.arange(reps), len(states)))


@pytest.mark.parametrize("with_slides", [True, False])
def test_a_stored_diagonal_that_slides_from_its_jittered_state_is_trained_as_the_move_made(with_slides):
    from envs import jitter_checks

    keeps, nowhere, slid = jitter_checks("four_rooms")
    stream = _walk_south_west_past_the_wall()
    policy, out = _train_jittered(stream, 5, jitter_keeps=keeps, goes_nowhere=nowhere,
                                  slid_moves=slid if with_slides else None)
    states = stream[0]
    beside = np.array([[0.01, -0.16], [0.015, -0.14], [0.01, -0.12]])  # SW slides S from here
    goal = np.array([-0.2, -0.25])
    with torch.no_grad():
        mode = policy.logits(as_tensor(beside), as_tensor(np.tile(goal, (3, 1)))).argmax(-1).numpy()
        stored = policy.logits(as_tensor(states[:1]), as_tensor(goal[None])).argmax(-1).item()
    assert stored == 6  # SW at the stored state either way
    if with_slides:
        assert out["policy_jitter_slid"] > 0.0 and (mode == 7).all()  # S: the move SW made there
    else:
        assert "policy_jitter_slid" not in out and (mode == 6).all()


def test_a_move_falls_short_where_it_slides_stops_or_is_clipped():
    from envs import jitter_checks

    (short,) = jitter_checks("four_rooms", ("falls_short",))
    N, NW, SW, S, NOOP = 3, 4, 6, 7, 0
    cases = [  # (state, action, falls short)
        ((0.002, -0.15), NW, True),   # beside the wall x = 0: slides N
        ((0.002, -0.15), SW, True),   # slides S
        ((0.05, -0.15), SW, False),   # through the door's corner (0, -0.2): the whole move
        ((0.002, -0.15), S, False),
        ((0.05, -0.10), 5, True),     # W into the wall: goes nowhere
        ((0.30, 0.58), N, True),      # clipped at the arena's edge
        ((0.002, -0.15), NOOP, False),
    ]
    states, actions, expected = (np.array([c[k] for c in cases]) for k in range(3))
    np.testing.assert_array_equal(short(states, actions), expected)
    with pytest.raises(ValueError, match=r"unknown hook\(s\) \['falls'\], accepted: jitter_keeps, goes_nowhere"):
        jitter_checks("four_rooms", ("falls",))


@pytest.mark.parametrize("into_walls", [True, False])
def test_a_stored_diagonal_that_slides_from_its_jittered_state_is_trained_away_there(into_walls):
    """policy.jitter_into_walls: the stored SW through the door's corner slides S from a state
    a hair off the wall x = 0; with the slides in the blocked-move term SW is no longer the
    policy's mode there (without: it is, the way the argmax cycles N / S beside the wall)."""
    from envs import jitter_checks

    keeps, nowhere, short = jitter_checks("four_rooms", ("jitter_keeps", "goes_nowhere", "falls_short"))
    stream = _walk_south_west_past_the_wall()
    policy, out = _train_jittered(stream, 5, jitter_keeps=keeps, goes_nowhere=short if into_walls else nowhere)
    beside = np.array([[0.01, -0.16], [0.015, -0.14], [0.01, -0.12]])  # SW slides S from here
    goal = np.array([-0.2, -0.25])
    with torch.no_grad():
        p = torch.softmax(policy.logits(as_tensor(beside), as_tensor(np.tile(goal, (3, 1)))), -1)[:, 6].numpy()
        stored = policy.logits(as_tensor(stream[0][:1]), as_tensor(goal[None])).argmax(-1).item()
    assert stored == 6  # SW at the stored state either way
    if into_walls:
        assert out["policy_jitter_nowhere"] > 0.0 and p.max() < 0.5
    else:
        assert p.min() > 0.8


def test_moves_into_walls_train_the_blocked_term_by_default_and_a_stored_config_keeps_them_off():
    from envs import jitter_checks
    from gear_core.config import PolicyConfig, RunConfig
    from tasks.train import jitter_hooks

    _, nowhere, short = jitter_checks("four_rooms", ("jitter_keeps", "goes_nowhere", "falls_short"))
    assert PolicyConfig().jitter_into_walls is True
    assert jitter_hooks(RunConfig(env="four_rooms"))["goes_nowhere"] is short
    off = RunConfig(env="four_rooms", policy=PolicyConfig(jitter_into_walls=False))
    assert jitter_hooks(off)["goes_nowhere"] is nowhere
    alone = RunConfig(env="four_rooms", policy=PolicyConfig(jitter_into_walls=True, jitter_blocked=False))
    assert jitter_hooks(alone)["goes_nowhere"] is short  # the slides' term needs no jitter_blocked
    assert jitter_hooks(RunConfig(env="pusher"))["goes_nowhere"] is None  # no jitter check there
    stored = RunConfig(env="four_rooms").to_dict()
    del stored["policy"]["jitter_into_walls"]  # a run stored before the field: what it did then
    assert RunConfig.from_dict(stored).policy.jitter_into_walls is False


def test_the_untried_mode_is_the_most_likely_action_not_taken_yet():
    from gear_core.policy import untried_mode

    logits = np.array([[0.1, 3.0, 2.0, -1.0], [0.1, 3.0, 2.0, -1.0], [0.1, 3.0, 2.0, -1.0], [5.0, 1.0, 0.0, 0.0]])
    tried = np.array([[0, 0, 0, 0], [0, 1, 0, 0], [1, 1, 1, 0], [1, 1, 1, 1]], dtype=bool)
    np.testing.assert_array_equal(untried_mode(logits, tried), [1, 2, 3, 0])  # all tried: the most likely
    with pytest.raises(ValueError, match=r"tried must have the logits' shape \(4, 4\), got \(4, 3\)"):
        untried_mode(logits, tried[:, :3])


class _WestThenNorth:
    """A policy whose mode is W everywhere, N its second choice, the rest far behind: from
    rho_0 (0.4, -0.4) +- 0.02, W runs along the row to the door in the wall x = 0; a start
    below the door's lower corner (y < -0.4) meets the wall there and pushes into it."""

    def action_logits(self, states, goals):
        logits = np.zeros((len(np.atleast_2d(states)), 9))
        logits[:, WEST], logits[:, 3] = 5.0, 4.0
        return logits

    def act(self, states, goals, rng, temperature=0.0):
        return self.action_logits(states, goals).argmax(axis=-1)


def test_the_memory_mode_does_not_push_into_a_wall_for_ever():
    """Greedy, the starts below the door's corner push W into the wall x = 0 till the horizon;
    with a memory of the moves tried, W at the wall is taken once, then N (the second choice),
    and W goes on through the door to the goal beyond it. Every start above the corner
    reaches it either way, by the same moves."""
    from gear_core.evaluation import evaluate_policy

    goal = np.array([-0.3, -0.38])  # the bottom-left room, on the door's row
    greedy = evaluate_policy(lambda: make_env("four_rooms"), _WestThenNorth(), 40, np.random.default_rng(3), goal=goal)
    memory = evaluate_policy(lambda: make_env("four_rooms"), _WestThenNorth(), 40, np.random.default_rng(3), goal=goal,
                             memory=True)
    below = np.array([t[0, 1] < -0.4 for t in greedy.trajectories])
    assert 5 <= below.sum() <= 35  # both kinds of start are there
    np.testing.assert_array_equal(greedy.success, ~below)
    assert memory.success.all()
    for t, a in zip(memory.trajectories, memory.actions):  # no move taken twice from one state
        pairs = [(tuple(np.round(s, 6)), int(x)) for s, x in zip(t[:-1], a)]
        assert len(pairs) == len(set(pairs))
    with pytest.raises(ValueError, match="the memory mode is greedy: temperature must be 0, got 1.0"):
        evaluate_policy(lambda: make_env("four_rooms"), _WestThenNorth(), 2, np.random.default_rng(3), goal=goal,
                        temperature=1.0, memory=True)


def test_a_move_memory_takes_each_move_once_from_a_state_then_the_most_likely():
    from gear_core.policy import MoveMemory

    memory, logits = MoveMemory(3), np.array([1.0, 3.0, 2.0])
    here, there = np.array([0.1, 0.2]), np.array([0.1, 0.2000001])  # equal to 6 decimals
    assert [memory.choose(logits, here), memory.choose(logits, there), memory.choose(logits, here)] == [1, 2, 0]
    assert memory.choose(logits, here) == 1  # all taken: the most likely
    assert memory.choose(logits, np.array([0.3, 0.2])) == 1  # another state: a fresh start
    with pytest.raises(ValueError, match=r"logits must be one row of 3 actions, got shape \(4,\)"):
        memory.choose(np.zeros(4), here)
