"""The MuJoCo benchmarks: API conformance, exact state handling, physics and oracles."""

import itertools
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import available_envs, env_spec, make_env
from envs.kitchen import EE_HIGH, JOINT_RANGE, START_EE, KitchenEnv, hook_point, kitchen_oracle
from envs.locobot import (FORWARD, FORWARD_STEP, NOOP, ROTATE_CCW, ROTATE_CW, ROBOT_RADIUS, LocobotEnv, forward_is_full,
                          goes_nowhere, jitter_keeps, wrap_theta)
from envs.occupancy import OccupancyGrid, distance_field, inflate_boxes, segments_hit_boxes
from envs.pusher import PusherEnv, pusher_oracle

ENV_CLASSES = {"locobot": LocobotEnv, "pusher": PusherEnv, "kitchen": KitchenEnv}


@pytest.fixture(scope="module")
def envs():
    return {name: cls() for name, cls in ENV_CLASSES.items()}


def test_registry_lists_the_mujoco_envs():
    assert {"four_rooms", "locobot", "pusher", "kitchen"} <= set(available_envs())
    assert isinstance(make_env("pusher"), PusherEnv)


# ---- API conformance, shared by the three envs -------------------------------------------
@pytest.mark.parametrize("name", sorted(ENV_CLASSES))
def test_check_env(envs, name):
    check_env(envs[name], skip_render_check=True)


@pytest.mark.parametrize("name", sorted(ENV_CLASSES))
def test_render_state_shape_and_goal_changes_image(envs, name):
    env = envs[name]
    s = env.backward_goal
    plain = env.render_state(s, None, size=64)
    with_goal = env.render_state(s, env.forward_goal, size=64)
    assert plain.shape == (64, 64, 3) and plain.dtype == np.uint8
    assert with_goal.shape == (64, 64, 3) and with_goal.dtype == np.uint8
    assert np.abs(plain.astype(int) - with_goal.astype(int)).sum() > 64 * 3  # the goal ghost shows
    # rendering leaves the simulated state alone
    env.reset(options={"state": s})
    env.render_state(env.forward_goal, env.backward_goal, size=32)
    np.testing.assert_array_equal(env.state, s)


@pytest.mark.parametrize("name", sorted(ENV_CLASSES))
def test_seeded_determinism(name):
    actions = np.random.default_rng(7).integers(ENV_CLASSES[name].spec_.n_actions, size=60)
    runs = []
    for _ in range(2):
        env = ENV_CLASSES[name]()
        env.reset(seed=3)
        states = [env.state]
        for a in actions:
            env.step(a)
            states.append(env.state)
        runs.append(np.array(states))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(np.diff(runs[0], axis=0)).sum() > 0  # the actions did something


@pytest.mark.parametrize("name", sorted(ENV_CLASSES))
def test_set_get_state_roundtrip_and_step_is_markov(envs, name):
    """reset(state) restores a stored state exactly, and the next step from it is the one
    the original run took (the state is the full state)."""
    env = envs[name]
    rng = np.random.default_rng(11)
    env.reset(seed=5)
    if name == "kitchen":  # start at the handle so the random walk moves the door
        env.reset(options={"state": np.array([0.1, EE_HIGH[1], 1.75, 0.0])})
    for _ in range(80):
        s = env.state
        a = int(rng.integers(env.spec_.n_actions))
        env.step(a)
        nxt = env.state
        env.reset(options={"state": s})
        np.testing.assert_array_equal(env.state, s)
        env.step(a)
        np.testing.assert_array_equal(env.state, nxt)


@pytest.mark.parametrize("name", sorted(ENV_CLASSES))
def test_rho0_and_oracle_shapes(envs, name):
    env = envs[name]
    rng = np.random.default_rng(0)
    s0 = env.sample_rho0(rng, 16)
    assert s0.shape == (16, env.spec_.state_dim)
    assert env.observation_space["observation"].contains(s0[0])
    d = env.oracle_distance(s0, env.forward_goal)
    assert d.shape == (16,) and np.all(d > 0)
    d2 = env.oracle_distance(s0.reshape(4, 4, -1), s0[:4])
    assert d2.shape == (4, 4)
    assert env.oracle_distance(env.forward_goal, env.forward_goal) == pytest.approx(
        0.05 if name == "pusher" else 0.0, abs=1e-9)


# ---- LoCoBot ---------------------------------------------------------------------------------
def test_locobot_headings_from_rho0_never_straddle_a_density_bin_edge(envs):
    env = envs["locobot"]
    spec = env.spec_
    starts = env.sample_rho0(np.random.default_rng(0), 200)
    assert np.all((starts[:, 2] > 0) & (starts[:, 2] < 1.0 / 6.0))
    np.testing.assert_array_less(np.abs(starts[:, :2] - [2.0, -1.0]), 0.05 + 1e-12)
    rng = np.random.default_rng(1)
    for s0 in starts[:20]:
        env.reset(options={"state": s0})
        for a in rng.choice([ROTATE_CW, ROTATE_CCW], size=30):
            env.step(a)
            turns = np.round((env.state[2] - s0[2]) * 6.0)  # whole 30 deg turns
            assert spec.density_bins[2] == 6  # 60 deg bins, edges at multiples of 60 deg
            frac = (env.state[2] - spec.low[2]) / (spec.high[2] - spec.low[2]) * spec.density_bins[2]
            assert int(np.floor(frac)) == int((turns + 6) % 12) // 2  # heading k*30deg+theta0 is in bin k//2
            assert 0.9 / 60 < frac - np.floor(frac) < 59.1 / 60  # at least about 1 deg from an edge


def test_locobot_forward_moves_exactly_quarter_metre_along_heading(envs):
    env = envs["locobot"]
    for theta in (0.0, 1.0 / 6.0, -0.5, 1.0, 0.75):
        start = np.array([-0.3, -1.2, theta])
        env.reset(options={"state": start})
        env.step(FORWARD)
        yaw = np.pi * theta
        expected = start[:2] + 0.25 * np.array([np.cos(yaw), np.sin(yaw)])
        np.testing.assert_allclose(env.state[:2], expected, atol=1e-12)
        assert env.state[2] == theta


def test_locobot_rotations_are_30_degrees_and_wrap(envs):
    env = envs["locobot"]
    env.reset(options={"state": np.array([2.0, -1.0, 0.0])})
    env.step(ROTATE_CCW)
    assert env.state[2] == pytest.approx(1.0 / 6.0, abs=1e-12)
    env.step(ROTATE_CW)
    env.step(ROTATE_CW)
    assert env.state[2] == pytest.approx(-1.0 / 6.0, abs=1e-12)
    for _ in range(11):
        env.step(ROTATE_CCW)
    assert env.state[2] == pytest.approx(1.0 / 6.0 * 10 - 2.0, abs=1e-9)  # wrapped past 1
    env.reset(options={"state": np.array([2.0, -1.0, 0.0])})
    for _ in range(12):
        env.step(ROTATE_CCW)
        assert -1.0 < env.state[2] <= 1.0
    assert env.state[2] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_array_equal(env.state[:2], [2.0, -1.0])
    env.step(NOOP)
    np.testing.assert_array_equal(env.state[:2], [2.0, -1.0])
    np.testing.assert_allclose(wrap_theta(np.array([1.2, -1.2, 3.0, 1.0])), [-0.8, 0.8, 1.0, 1.0])


def test_locobot_stops_at_furniture_and_walls(envs):
    env = envs["locobot"]
    # facing +x towards the table, whose left face is at x = -0.2
    env.reset(options={"state": np.array([-0.7, 0.3, 0.0])})
    env.step(FORWARD)
    np.testing.assert_allclose(env.state, [-0.45, 0.3, 0.0], atol=1e-12)
    env.step(FORWARD)
    contact_x = -0.2 - ROBOT_RADIUS
    assert contact_x - 1e-3 <= env.state[0] <= contact_x
    stopped = env.state
    env.step(FORWARD)
    np.testing.assert_array_equal(env.state, stopped)
    assert not env.collides(stopped)
    assert env.collides(stopped + np.array([0.002, 0.0, 0.0]))
    # a pose set inside the couch's reach is not a trap: a move that ends free escapes
    env.reset(options={"state": np.array([-0.8, 0.3, 0.0])})
    assert env.collides(env.state)
    env.step(FORWARD)
    np.testing.assert_allclose(env.state, [-0.55, 0.3, 0.0], atol=1e-12)
    # the east wall's inner face is at x = 3
    env.reset(options={"state": np.array([2.0, -1.0, 0.0])})
    for _ in range(5):
        env.step(FORWARD)
    assert 3.0 - ROBOT_RADIUS - 1e-3 <= env.state[0] <= 3.0 - ROBOT_RADIUS


def test_locobot_geometric_model_agrees_with_the_mujoco_sweep(envs):
    """The policy's jitter checks model LoCoBot's contacts in the plane (a disc against the
    obstacle boxes, no MuJoCo call): from 400 free poses at any heading, whether forward drives
    its whole step, and, once it has driven into contact, whether it goes nowhere, read the
    same as the env's own sweep (measured: 3,000 of 3,000 and 2,999 of 3,000)."""
    env = envs["locobot"]
    rng = np.random.default_rng(1)
    starts = env.sample_free_states(rng, 400)
    starts[:, 2] = rng.uniform(-1.0, 1.0, len(starts))
    full, at_contact, stays = [], [], []
    for s in starts:
        env.reset(options={"state": s})
        env.step(FORWARD)
        full.append(abs(np.linalg.norm(env.state[:2] - s[:2]) - FORWARD_STEP) < 1e-9)
        at_contact.append(env.state.copy())
        env.step(FORWARD)
        stays.append(np.linalg.norm(env.state[:2] - at_contact[-1][:2]) < 1e-3)
    full, stays = np.array(full), np.array(stays)
    assert 0.5 < full.mean() < 0.95  # both kinds of pose are there
    np.testing.assert_array_equal(forward_is_full(starts), full)
    modelled = goes_nowhere(np.array(at_contact), np.full(len(at_contact), FORWARD))
    assert stays.sum() >= 40 and (modelled == stays).mean() >= 0.99
    # the no-op goes nowhere, the turns always turn
    assert goes_nowhere(starts[:3], np.array([NOOP, ROTATE_CW, ROTATE_CCW])).tolist() == [True, False, False]


def test_locobot_jittered_heading_keeps_a_forward_only_where_it_still_drives_its_step(envs):
    """1 cm from the east wall's inner face (x = 3) facing +y, forward drives its whole step
    along the wall; the same pose turned 15 degrees towards the wall runs into it: that
    forward is refused (turned away from it, kept), and the turns and the no-op are kept
    whatever the heading. The env's own step says the same."""
    env = envs["locobot"]
    x = 3.0 - ROBOT_RADIUS - 0.01
    stored = np.array([[x, -1.0, 0.5]] * 6)
    turned = stored + np.array([0.0, 0.0, 1.0]) * np.array([-1, 1, -1, -1, 1, -1])[:, None] / 12.0
    actions = np.array([FORWARD, FORWARD, ROTATE_CW, ROTATE_CCW, NOOP, NOOP])
    assert jitter_keeps(stored, actions, turned).tolist() == [False, True, True, True, True, True]
    for pose, whole in ((stored[0], True), (turned[0], False), (turned[1], True)):
        env.reset(options={"state": pose})
        env.step(FORWARD)
        assert bool(abs(np.linalg.norm(env.state[:2] - pose[:2]) - FORWARD_STEP) < 1e-9) == whole


def test_locobot_random_walk_never_enters_furniture(envs):
    env = envs["locobot"]
    env.reset(seed=1)
    rng = np.random.default_rng(2)
    xy = []
    for a in rng.choice(4, size=400, p=[0.2, 0.2, 0.55, 0.05]):
        env.step(a)
        assert not env.collides(env.state)
        xy.append(env.state[:2])
    xy = np.array(xy)
    assert np.ptp(xy[:, 0]) > 1.0 and np.ptp(xy[:, 1]) > 0.5  # it explores


def test_locobot_oracle_goes_around_the_couch(envs):
    env = envs["locobot"]
    a, b = np.array([-2.2, -0.5, 0.0]), np.array([-0.4, -0.5, 0.0])
    straight = 1.8
    # shortest path over (or under) the couch inflated by the robot radius:
    # (-2.2,-0.5) -> (-1.83, 0.58) -> (-0.77, 0.58) -> (-0.4, -0.5)
    leg = np.hypot(0.37, 1.08)
    around = 2 * leg + 1.06
    d = env.oracle_distance(a, b)
    assert d > straight + 1.0
    assert around - 0.02 <= d <= around * 1.08 + 0.05  # 8-connected grid overestimates a little
    assert env.oracle_distance(b, a) == pytest.approx(d, abs=0.02)
    # in line of sight the distance is the exact Euclidean one, heading ignored
    p, q = np.array([2.0, -1.0, 0.3]), np.array([2.5, -1.6, -0.9])
    assert env.oracle_distance(p, q) == pytest.approx(np.hypot(0.5, 0.6), abs=1e-12)
    assert env.is_success(np.array([2.0, -1.0, 0.0]), np.array([2.2, -1.1, 1.0]))
    assert not env.is_success(np.array([2.0, -1.0, 0.0]), np.array([2.3, -1.0, 0.0]))


def test_locobot_oracle_many_goals_is_consistent(envs):
    env = envs["locobot"]
    rng = np.random.default_rng(4)
    s = env.sample_free_states(rng, 40)
    g = env.sample_free_states(rng, 40)
    d = env.oracle_distance(s, g)
    straight = np.linalg.norm(s[:, :2] - g[:, :2], axis=-1)
    assert np.all(np.isfinite(d)) and np.all(d >= straight - 1e-12)
    # one goal against many states gives the same numbers as pair by pair
    one = env.oracle_distance(s, g[0])
    np.testing.assert_allclose(one, [env.oracle_distance(x, g[0]) for x in s], atol=1e-6)


def test_distance_field_in_closed_form():
    free = np.ones((5, 5), dtype=bool)
    free[1:4, 2] = False  # a wall in the middle column
    f = distance_field(free, (2, 0), resolution=0.1)
    assert f[2, 1] == pytest.approx(0.1)
    assert f[0, 0] == pytest.approx(0.2)
    # around the wall, no corner cutting: (2,0) -> (1,1) diag -> (0,1) -> (0,2) -> (0,3)
    # -> (1,4) diag -> (2,4): 4 straight and 2 diagonal moves
    assert f[2, 4] == pytest.approx(0.1 * (4 + 2 * np.sqrt(2)))
    assert np.isinf(f[2, 2])
    grid = OccupancyGrid.from_boxes((0.0, 0.0), (1.0, 1.0), 0.1, np.array([[0.5, 0.5, 0.2, 0.2]]))
    assert grid.shape == (10, 10) and grid.free.sum() == 100 - 16
    assert segments_hit_boxes(np.array([0.0, 0.5]), np.array([1.0, 0.5]), np.array([[0.5, 0.5, 0.2, 0.2]]))
    assert not segments_hit_boxes(np.array([0.0, 0.9]), np.array([1.0, 0.9]), np.array([[0.5, 0.5, 0.2, 0.2]]))


# ---- Pusher ----------------------------------------------------------------------------------
def test_pusher_hand_moves_two_cm_and_puck_stays_without_contact(envs):
    env = envs["pusher"]
    start = np.array([0.2, 0.6, -0.2, 0.5])
    env.reset(options={"state": start})
    env.step(1)  # east
    np.testing.assert_allclose(env.state, [0.22, 0.6, -0.2, 0.5], atol=1e-12)
    env.step(6)  # south-west
    np.testing.assert_allclose(env.state, [0.2, 0.58, -0.2, 0.5], atol=1e-12)
    rng = np.random.default_rng(0)
    for a in rng.integers(9, size=40):
        env.step(a)
        assert np.linalg.norm(env.state[:2] - env.state[2:]) > 0.1  # never near the puck
    np.testing.assert_array_equal(env.state[2:], start[2:])  # the puck did not move at all


def test_pusher_push_moves_puck_and_it_stops_when_pushing_stops(envs):
    env = envs["pusher"]
    env.reset(options={"state": np.array([-0.15, 0.45, -0.15, 0.55])})
    for _ in range(8):
        env.step(3)  # north
    s = env.state
    np.testing.assert_allclose(s[:2], [-0.15, 0.61], atol=1e-12)
    assert 0.62 < s[3] < 0.66 and abs(s[2] + 0.15) < 1e-3  # pushed about 0.09 straight up
    assert s[3] - s[1] == pytest.approx(0.035, abs=0.005)  # finger and puck in contact
    env.step(0)
    np.testing.assert_array_equal(env.state, s)  # no-op: nothing slides on
    env.step(1)  # east is blocked by the wall (x -0.125..-0.075, y up to 0.65)
    np.testing.assert_array_equal(env.state, s)
    # a hand set inside a wall is not stuck: it may move to where it overlaps less
    env.reset(options={"state": np.array([-0.1, 0.5, 0.2, 0.6])})
    env.step(5)  # west
    np.testing.assert_allclose(env.state[:2], [-0.12, 0.5], atol=1e-12)


def test_pusher_made_moves_names_the_slid_diagonal_by_the_straight_move_it_made(envs):
    """Beside wall 1's left face (x -0.125; the finger, radius 0.015, at x -0.15) NE moves
    the finger up only: the step is named N; a move the action names, a clip at the hand's
    range and a finger that did not move keep their stored action."""
    env = envs["pusher"]
    cases = [  # (start, action, the action made_moves names)
        ([-0.15, 0.55, 0.2, 0.6], 2, 3),    # NE against the wall: N
        ([-0.15, 0.55, 0.2, 0.6], 8, 7),    # SE against the wall: S
        ([-0.2, 0.55, 0.2, 0.6], 2, 2),     # NE in the open: as stored
        ([-0.295, 0.55, 0.2, 0.6], 5, 5),   # W clipped at x = -0.3 (a 0.005 move no action names)
        ([-0.15, 0.55, 0.2, 0.6], 1, 1),    # E into the wall: the finger does not move
    ]
    states, actions, nexts = [], [], []
    for start, a, _ in cases:
        env.reset(options={"state": np.array(start)})
        states.append(env.state.copy())
        env.step(a)
        actions.append(a)
        nexts.append(env.state.copy())
    np.testing.assert_allclose(nexts[0][:2], [-0.15, 0.57], atol=1e-12)  # the slide itself
    named = type(env).made_moves(np.array(states), np.array(actions), np.array(nexts))
    assert named.tolist() == [want for _, _, want in cases]
    assert actions == [a for _, a, _ in cases]  # the stored actions are not changed in place


def test_pusher_puck_is_not_squeezed_through_a_wall(envs):
    env = envs["pusher"]
    env.reset(options={"state": np.array([-0.24, 0.55, -0.2, 0.55])})
    for _ in range(6):
        env.step(1)  # east, towards the first wall's left face at x = -0.125
    s = env.state
    np.testing.assert_allclose(s[:2], [-0.18, 0.55], atol=1e-12)  # refused once blocked
    assert -0.15 < s[2] < -0.125 - 0.02  # the puck (radius 0.02) stays left of the wall
    assert s[3] == pytest.approx(0.55, abs=1e-3)


def test_pusher_random_policy_explores_and_stays_in_bounds(envs):
    env = envs["pusher"]
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    states = []
    for a in rng.integers(9, size=1500):
        env.step(a)
        states.append(env.state)
    states = np.array(states)
    assert np.all(states >= env.spec_.low - 1e-12) and np.all(states <= env.spec_.high + 1e-12)
    assert np.ptp(states[:, 0]) > 0.4 and np.ptp(states[:, 1]) > 0.25  # the hand roams, over the wall
    assert np.ptp(states[:, 2:], axis=0).max() > 0.03  # and pushes the puck around


def test_pusher_oracle_and_success_in_closed_form(envs):
    env = envs["pusher"]
    s = np.array([0.0, 0.6, 0.2, 0.6])
    g = np.array([0.3, 0.5, 0.2, 0.7])
    assert pusher_oracle(s, g) == pytest.approx(0.2 + 0.1)
    assert env.oracle_distance(s, g) == pytest.approx(0.2 + 0.1)  # in sight: the straight line
    s_touch = np.array([0.18, 0.6, 0.2, 0.6])
    assert env.oracle_distance(s_touch, g) == pytest.approx(0.05 + 0.1)  # finger term floored at 0.05
    assert env.is_success(np.array([0.3, 0.7, 0.2, 0.66]), g)  # puck 0.04 away; hand ignored
    assert not env.is_success(np.array([0.1, 0.7, 0.2, 0.64]), g)
    env.reset(options={"state": np.array([0.1, 0.6, 0.15, 0.68]), "goal": env.forward_goal})
    assert env._info()["is_success"] is True


def test_pusher_oracle_goes_round_the_walls(envs):
    """The default oracle measures the puck's way round the walls: from between the walls
    at (0.05, 0.70) down past wall 2's lower corners (grown by the puck's radius less the
    5 mm a push may press it in, 0.015: at x 0.06 and 0.14, y 0.535) and up to the goal:
    0.170 + 0.090 + 0.154 = 0.414 in closed form (the grid's 5 mm cells add at most a few
    mm). The straight line (GEAR's) says 0.13, and puts this parked puck ahead of the same
    puck pushed down to the gap, which the way on goes through."""
    env = envs["pusher"]
    goal = np.asarray(env.forward_goal)
    parked = np.array([0.05, 0.65, 0.05, 0.70])  # finger 0.05 from the puck: the floor
    in_gap = np.array([0.05, 0.45, 0.05, 0.50])
    way = np.hypot(0.005, 0.17) + 0.09 + np.hypot(0.035, 0.15)
    assert env.oracle_distance(parked, goal) == pytest.approx(0.05 + way, abs=0.006)
    assert env.oracle_distance(in_gap, goal) < env.oracle_distance(parked, goal)
    assert pusher_oracle(in_gap, goal) > pusher_oracle(parked, goal)
    straight = PusherEnv(oracle="straight")
    assert straight.oracle_distance(parked, goal) == pytest.approx(0.05 + np.hypot(0.13, 0.02))
    # never shorter than the straight line, exact where the puck sees the goal
    rng = np.random.default_rng(0)
    states = rng.uniform((-0.3, 0.45, -0.26, 0.49), (0.3, 0.75, 0.26, 0.71), size=(2000, 4))
    goals = np.broadcast_to(goal, states.shape)
    assert np.all(env.oracle_distance(states, goals) >= pusher_oracle(states, goals) - 1e-12)
    sees = ~segments_hit_boxes(states[:, 2:], goals[:, 2:], inflate_boxes(env.walls, 0.015))
    assert sees.sum() > 100
    np.testing.assert_allclose(env.oracle_distance(states[sees], goals[sees]), pusher_oracle(states[sees], goals[sees]))
    with pytest.raises(ValueError, match="unknown pusher oracle 'geodesic'; accepted: paths, straight"):
        PusherEnv(oracle="geodesic")


def test_pusher_teleop_takes_the_puck_around_both_walls_and_back(envs):
    """The teleoperation script (warm-start demos) moves the puck only through the
    env's actions: from each of 10 rho_0 samples to the task goal, and reset-free
    back and forth three times from the last of them."""
    env = envs["pusher"]
    rng = np.random.default_rng(3)
    lengths = []
    for _ in range(10):
        env.reset(options={"state": env.sample_rho0(rng), "goal": env.forward_goal})
        lengths.append(sum(1 for a in env.teleop_actions(0) if env.step(a) is not None))
        assert env.is_success(env.state, env.forward_goal)
        assert env.state[2] > 0.125  # right of wall 2: it went round, not through
    assert max(lengths) <= env.spec_.eval_horizon and min(lengths) > 60  # the route is long
    for k in range(6):
        goal = env.backward_goal if k % 2 == 0 else env.forward_goal
        for a in env.teleop_actions(1 - k % 2):
            env.step(a)
        assert env.is_success(env.state, goal), (k, env.state)


def test_pusher_teleop_moves_on_when_a_wall_blocks_the_way_behind_the_puck(envs):
    """The puck left on top of wall 1 (a disturbed demo's state): the first segment's
    push (up) needs the finger inside the wall, so the operator goes on to the next
    segment (right, over the wall) and still reaches the task goal, where it used to
    give up after 12 steps."""
    env = envs["pusher"]
    for state in ((-0.1, 0.71, -0.09, 0.67), (-0.06, 0.63, -0.108, 0.67)):
        env.reset(options={"state": np.array(state), "goal": env.forward_goal})
        steps = sum(1 for a in env.teleop_actions(0) if env.step(a) is not None)
        assert env.is_success(env.state, env.forward_goal) and 20 < steps <= env.spec_.eval_horizon, (state, steps)


def test_kitchen_teleop_opens_the_door_along_its_arc_and_shuts_it(envs):
    """The Kitchen operator (warm-start demos) hooks the handle and follows it round
    (a straight pull slips off at about -0.28 rad): from each of 5 rho_0 samples to the
    task goal, within 0.03 rad of its angle, then reset-free back, forth, back, forth and back."""
    env = envs["kitchen"]
    rng = np.random.default_rng(5)
    for _ in range(5):
        env.reset(options={"state": env.sample_rho0(rng), "goal": env.forward_goal})
        n = sum(1 for a in env.teleop_actions(0) if env.step(a) is not None)
        assert env.is_success(env.state, env.forward_goal) and abs(env.state[3] - env.forward_goal[3]) < 0.03
        assert 30 <= n <= 50, n  # ~20 moves to the slot, ~20 along the arc
    for k in range(5):
        direction = 1 - k % 2
        goal = env.backward_goal if direction == 1 else env.forward_goal
        for a in env.teleop_actions(direction):
            env.step(a)
        assert env.is_success(env.state, goal), (k, env.state)
    assert np.abs(env.state[:3] - START_EE).max() < 0.0125 + 0.005
    # an open door with the fingertip off the handle: the operator hands over at once
    env.reset(options={"state": np.array([0.3, 0.3, 1.9, -0.5]), "goal": env.forward_goal})
    assert list(env.teleop_actions(0)) == [] and list(env.teleop_actions(1)) == []
    with pytest.raises(ValueError, match="direction must be 0 .* got 2"):
        next(iter(env.teleop_actions(2)))


def test_envs_without_a_teleop_script_say_so(envs):
    from envs import has_teleop, teleop_envs

    assert teleop_envs() == ["kitchen", "pusher"] and not has_teleop("locobot") and not has_teleop("mars")
    with pytest.raises(NotImplementedError, match="env 'locobot' has no teleoperation script"):
        next(iter(envs["locobot"].teleop_actions(0)))


# ---- Kitchen ---------------------------------------------------------------------------------
def _hook_and_pull(env: KitchenEnv, n_pull: int) -> list[np.ndarray]:
    env.reset(options={"state": env.backward_goal})
    for a in [6] * 4 + [3] * 8 + [2] * 8:  # down, towards the door, behind the handle
        env.step(a)
    states = [env.state]
    for _ in range(n_pull):  # pull along the door's arc, staying behind the handle
        s = env.state
        env.step(2 if s[0] > hook_point(s[3])[0] + 0.0125 else 4)
        states.append(env.state)
    return states


def test_kitchen_door_moves_only_when_the_handle_is_pulled(envs):
    env = envs["kitchen"]
    env.reset(options={"state": env.backward_goal})
    rng = np.random.default_rng(0)
    for a in rng.integers(7, size=150):
        if env.state[1] + (a == 3) * 0.025 > 0.55:  # keep well away from the door
            a = 4
        env.step(a)
        assert env.state[3] == 0.0
    states = np.array(_hook_and_pull(env, 20))
    np.testing.assert_allclose(states[0], [0.1, EE_HIGH[1], 1.75, 0.0], atol=1e-12)
    assert states[-1, 3] < -0.7  # opened by pulling
    assert np.all(np.diff(states[:, 3]) <= 1e-9)  # pulling never closes it
    assert np.any(env.is_success(states, env.forward_goal))


def test_kitchen_pushing_the_door_closes_it(envs):
    env = envs["kitchen"]
    env.reset(options={"state": np.array([-0.225, 0.439, 1.75, -0.8])})
    for _ in range(10):
        env.step(1)  # +x against the outer face of the open door
    assert -0.55 < env.state[3] < -0.45


def test_kitchen_joint_stays_in_range_over_random_actions(envs):
    env = envs["kitchen"]
    for door, seed in ((0.0, 0), (-1.0, 0), (-1.1, 1)):
        env.reset(options={"state": np.array([0.1, EE_HIGH[1], 1.75, door])})
        rng = np.random.default_rng(seed)
        angles = []
        for a in rng.integers(7, size=300):
            env.step(a)
            angles.append(env.state[3])
            assert JOINT_RANGE[0] <= env.state[3] <= JOINT_RANGE[1]
            assert env.observation_space["observation"].contains(env.state)
        if door > -1.05:
            assert np.ptp(angles) > 0.05  # the random walk did push the door around


def test_kitchen_door_stop_keeps_every_state_undoable(envs):
    """v1's door stops at -1.1 rad, where a push at the box's -x side still turns it
    back; without the stop (v0) the door swings past, to where nothing in the box can."""
    import gymnasium

    env = envs["kitchen"]
    assert JOINT_RANGE == (-1.1, 0.0) and env.spec_.state_low[3] == -1.1
    env.reset(options={"state": np.array([-0.25, 0.288, 1.7, -1.1])})
    env.step(1)  # +x on the door's front face near its free edge
    assert env.state[3] > -1.1 + 0.01
    # inside the door's swing a -x push opens it further (a random step seen in a v0 run)
    inside = np.array([-0.225, 0.464, 1.75, -1.092])
    env.reset(options={"state": inside})
    env.step(2)
    assert env.state[3] == pytest.approx(-1.1, abs=1e-6)
    with pytest.warns(DeprecationWarning, match="Kitchen-v0 is out of date"):
        old = gymnasium.make("gear/Kitchen-v0").unwrapped
    assert old.door_range == (-2.094, 0.0) and old.spec_.state_low[3] == -2.094
    assert env_spec("kitchen").state_low[3] == -1.1  # v0's spec is its own instance's
    old.reset(options={"state": inside})
    old.step(2)
    assert old.state[3] < -1.13
    tried = 0
    for x, y in itertools.product((-0.25, -0.2375, -0.225), np.arange(0.25, 0.45, 0.0125)):
        for z in (1.7, 1.75, 1.8):  # at -1.25 (a v0 run got there) no such push closes it
            old.reset(options={"state": np.array([x, y, z, -1.25])})
            if old.data.ncon:  # a set state inside the door's geometry: no move reaches it
                continue
            tried += 1
            old.step(1)
            assert old.state[3] <= -1.25 + 1e-9, y
    assert tried >= 10, tried


def test_kitchen_oracle_in_closed_form():
    np.testing.assert_allclose(hook_point(0.0), [0.1, EE_HIGH[1], 1.75], atol=1e-12)
    goal = np.array([0.0, 0.4, 1.75, -0.75])
    near = np.array([0.0, 0.5, 1.75, -0.70])
    assert kitchen_oracle(near, goal) == pytest.approx(0.1 + 0.05)
    far = np.array([*START_EE, 0.0])
    expected = np.linalg.norm(START_EE - hook_point(0.0)) + 1.0 + 0.75
    assert kitchen_oracle(far, goal) == pytest.approx(expected)
    assert kitchen_oracle(np.stack([near, far]), goal).shape == (2,)


def test_every_env_is_a_registered_gymnasium_id_that_passes_check_env():
    import warnings

    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from envs import GYMNASIUM_IDS, available_envs, env_spec

    assert sorted(GYMNASIUM_IDS) == sorted(set(available_envs()) | {"kitchen"})
    for name in available_envs():
        gym_id, _, steps = GYMNASIUM_IDS[name]
        assert steps == env_spec(name).episode_length, name
        env = gymnasium.make(gym_id)
        assert env.spec.id == gym_id and env.spec.max_episode_steps == steps
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        assert [str(w.message) for w in caught] == [], name
        obs, _ = env.reset(seed=0)
        for t in range(steps):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated:
                break
        assert truncated or terminated  # the time limit ends an episode at the env's length
        env.close()


def test_a_run_chooses_the_pusher_s_oracle_and_stored_runs_keep_the_straight_line():
    """``RunConfig.oracle`` picks the synthetic human the run's envs are built with; an
    env without that oracle is refused before any work, naming what it accepts; a run
    stored before the field existed resumes with the oracle it ran (the straight line)."""
    from flows.gear_flow import build_config, effective_params
    from gear_core.config import RunConfig

    cfg = build_config("pusher", "gear", "oracle", 3000, 0, {"oracle": "straight"})
    env = make_env(cfg.env, cfg.oracle)
    assert env.oracle == "straight" and make_env("pusher").oracle == "paths"
    parked = np.array([0.05, 0.65, 0.05, 0.70])
    assert env.oracle_distance(parked, np.asarray(env.forward_goal)) == pytest.approx(pusher_oracle(parked, env.forward_goal))
    assert effective_params(cfg)["effective.oracle"] == "straight"
    assert effective_params(build_config("pusher", "gear", "oracle", 3000, 0, {}))["effective.oracle"] == "paths"
    with pytest.raises(ValueError, match="oracle='paths': env 'four_rooms' accepts none"):
        build_config("four_rooms", "gear", "oracle", 3000, 0, {"oracle": "paths"})
    with pytest.raises(ValueError, match="oracle='geodesic': env 'pusher' accepts paths, straight"):
        build_config("pusher", "gear", "oracle", 3000, 0, {"oracle": "geodesic"})
    with pytest.raises(ValueError, match="unknown oracle 'paths' for env 'locobot'"):
        make_env("locobot", "paths")
    stored = RunConfig(env="pusher").to_dict()
    del stored["oracle"]  # as run.json held it before the field
    assert RunConfig.from_dict(stored).oracle == "straight"
    stored["env"] = "four_rooms"
    assert RunConfig.from_dict(stored).oracle == ""


@pytest.mark.parametrize("name", ["pusher", "locobot"])
def test_the_oracle_of_one_state_equals_the_batched_one(envs, name):
    """An env step asks the oracle for one state (``GeodesicDistance``'s plain-Python
    path, the goal's legs kept while the goal stays): the same numbers as the batched
    arrays, for a goal held and for goals that change every call, states off the arena
    included."""
    env = envs[name]
    rng = np.random.default_rng(7)
    low, high = np.asarray(env.spec_.low), np.asarray(env.spec_.high)
    states = rng.uniform(low - 0.05, high + 0.05, size=(600, len(low)))
    goals = rng.uniform(low, high, size=(600, len(low)))
    goals[:300] = np.asarray(env.forward_goal)
    batched = env.oracle_distance(states, goals)
    one = np.array([float(env.oracle_distance(s, g)) for s, g in zip(states, goals)])
    np.testing.assert_allclose(one, batched, rtol=0, atol=1e-12)
    assert np.ptp(batched) > 0.5  # the pairs span near and far, in sight and round obstacles
