"""Four Rooms: geometry of the oracle, walls, determinism, Gymnasium compliance."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env
from envs.four_rooms import FOUR_ROOMS_SPEC, WALLS, move
from envs.geometry import segments_block


@pytest.fixture
def env():
    return make_env("four_rooms")


def test_passes_gymnasium_env_checker(env):
    check_env(env, skip_render_check=True)


def test_straight_line_distance_inside_a_room(env):
    assert env.oracle_distance(np.array([0.1, 0.1]), np.array([0.4, 0.5])) == pytest.approx(0.5)


def test_distance_through_one_door_bends_at_the_door_corner(env):
    # top-left room to bottom-left room: the straight line crosses the wall at y=0 left
    # of the door (x in (-0.4, -0.2)), so the path bends at the corner (-0.4, 0)
    s, g = np.array([-0.5, 0.3]), np.array([-0.5, -0.3])
    corner = np.array([-0.4, 0.0])
    expected = np.linalg.norm(s - corner) + np.linalg.norm(corner - g)
    assert env.oracle_distance(s, g) == pytest.approx(expected)
    assert expected > np.linalg.norm(s - g) + 0.01


def test_distance_from_start_to_task_goal_goes_through_three_doors(env):
    start, goal = np.array([0.4, -0.4]), np.array([0.25, 0.25])
    corners = [np.array(c) for c in ((0.0, -0.2), (-0.2, 0.0), (0.0, 0.2))]
    pts = [start, *corners, goal]
    expected = sum(np.linalg.norm(a - b) for a, b in zip(pts[:-1], pts[1:]))
    assert env.oracle_distance(start, goal) == pytest.approx(expected)
    assert expected == pytest.approx(1.2678, abs=1e-3)


def test_oracle_is_vectorised_and_symmetric(env):
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.6, 0.6, (200, 2))
    b = rng.uniform(-0.6, 0.6, (200, 2))
    d = env.oracle_distance(a, b)
    assert d.shape == (200,)
    np.testing.assert_allclose(d, env.oracle_distance(b, a))
    assert (d >= np.linalg.norm(a - b, axis=1) - 1e-12).all()


def test_walls_block_moves_and_robot_slides_along_them():
    # straight into the wall y=0 (x=0.3 is wall on the right half): blocked
    pos = np.array([0.3, 0.03])
    assert np.allclose(move(pos, np.array([0.0, -0.05])), pos)
    # diagonal into the wall: the vertical part is dropped, the robot slides east
    assert np.allclose(move(pos, np.array([0.05, -0.05])), [0.35, 0.03])
    # through the door at x in (-0.4, -0.2): allowed
    assert np.allclose(move(np.array([-0.3, 0.02]), np.array([0.0, -0.05])), [-0.3, -0.03])
    assert not segments_block(np.array([[-0.3, 0.02]]), np.array([[-0.3, -0.03]]), WALLS, touching=True)[0]


def test_no_random_walk_ever_crosses_a_wall(env):
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    prev = env.state
    for _ in range(3000):
        env.step(int(rng.integers(9)))
        cur = env.state
        assert not segments_block(prev[None], cur[None], WALLS, touching=False)[0]
        assert np.all(np.abs(cur) <= 0.6 + 1e-12)
        prev = cur


def test_seeded_determinism(env):
    other = make_env("four_rooms")
    o1, _ = env.reset(seed=42)
    o2, _ = other.reset(seed=42)
    np.testing.assert_array_equal(o1["observation"], o2["observation"])
    actions = np.random.default_rng(0).integers(0, 9, 500)
    for a in actions:
        env.step(int(a))
        other.step(int(a))
    np.testing.assert_array_equal(env.state, other.state)
    o3, _ = make_env("four_rooms").reset(seed=43)
    assert not np.array_equal(o1["observation"], o3["observation"])


def test_step_never_terminates_and_reports_success(env):
    goal = np.array([0.4, -0.4])
    env.reset(seed=0, options={"state": np.array([0.42, -0.41]), "goal": goal})
    _, reward, terminated, truncated, info = env.step(0)
    assert (terminated, truncated) == (False, False)
    assert info["is_success"] and reward == 1.0
    assert info["oracle_distance"] == pytest.approx(np.hypot(0.02, 0.01))


def test_farthest_goal_reachable_within_the_evaluation_horizon(env):
    d = env.oracle_distance(env.backward_goal, env.forward_goal)
    assert d / 0.05 < FOUR_ROOMS_SPEC.eval_horizon / 3


def test_render_shows_state_and_goal(env):
    img = env.render_state(np.array([0.4, -0.4]), size=96)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    with_goal = env.render_state(np.array([0.4, -0.4]), np.array([0.25, 0.25]), size=96)
    assert (with_goal != img).any(axis=-1).sum() > 10
    moved = env.render_state(np.array([-0.4, 0.4]), size=96)
    assert (moved != img).any()


def test_unknown_env_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown env 'mars'.*four_rooms"):
        make_env("mars")



@pytest.mark.parametrize("start, delta, axis", [
    ((0.6, -0.05), (0.0, 0.05), 1),    # up the right edge, into the end of the wall y = 0
    ((0.6, 0.05), (0.0, -0.05), 1),    # and down it
    ((-0.6, -0.05), (0.0, 0.05), 1),   # the left edge, the wall (-0.6, 0)-(-0.4, 0)
    ((-0.05, -0.6), (0.05, 0.0), 0),   # the bottom edge, the wall (0, -0.6)-(0, -0.4)
    ((0.05, 0.6), (-0.05, 0.0), 0),    # the top edge, the wall (0, 0.4)-(0, 0.6)
    ((0.55, -0.05), (0.05, 0.05), 1),  # diagonally into the corner where wall and edge meet
])
def test_a_wall_that_meets_the_arena_edge_has_no_gap_there(env, start, delta, axis):
    """A move along the edge may not pass the end of a wall that meets it (it used to:
    (0.6, -0.05) -> N -> (0.6, 0.0) -> N -> (0.6, 0.05)), and the oracle's paths go
    round through the doors."""
    pos = np.array(start)
    for _ in range(3):
        pos = move(pos, np.array(delta))
        assert np.sign(pos[axis]) == np.sign(start[axis]), pos  # never on the wall, never past it
    beyond = np.array(start)
    beyond[axis] = -beyond[axis]
    assert env.oracle_distance(np.array(start), beyond) > 0.4  # the straight line is 0.1-0.12


def test_v0_keeps_the_old_gap_for_data_stored_then():
    import gymnasium

    old, new = gymnasium.make("gear/FourRooms-v0").unwrapped, gymnasium.make("gear/FourRooms-v1").unwrapped
    for env, y_after in ((old, 0.05), (new, -0.05)):
        env.reset(seed=0, options={"state": np.array([0.6, -0.05])})
        for _ in range(2):
            env.step(3)  # N
        assert env.state == pytest.approx([0.6, y_after])


def test_four_rooms_is_registered_when_the_mujoco_envs_were_imported_first():
    """Registration is lazy; importing ``envs.mujoco_envs`` first (which registers the
    MuJoCo envs) once left Four Rooms out of the registry: `unknown env 'four_rooms'`."""
    import os
    import subprocess
    import sys

    code = "import envs.mujoco_envs, envs; print(','.join(envs.available_envs())); envs.make_env('four_rooms')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, MUJOCO_GL="egl"))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().split(",") == ["four_rooms", "kitchen", "locobot", "pusher"]


def _point_segment_distance(points: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    d = q - p
    t = np.clip(((points - p) @ d) / max(float(d @ d), 1e-18), 0.0, 1.0)
    return np.linalg.norm(points - (p + t[:, None] * d), axis=1)


def _walk_touches(env, steps: int, seed: int) -> int:
    """Moves of a random walk on ``env`` from the start that touch a wall's end."""
    ends = np.unique(np.concatenate([WALLS[:, :2], WALLS[:, 2:]]), axis=0)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed, options={"state": np.array([0.4, -0.4])})
    touched = 0
    for a in rng.integers(1, 9, steps):
        before = env.state.copy()
        env.step(int(a))
        touched += bool((_point_segment_distance(ends, before, env.state.copy()) < 1e-9).any())
    return touched


def test_closed_ends_block_a_move_through_a_doors_corner_and_gears_four_rooms_passes():
    """``gear/FourRoomsClosedEnds-v0``: a move that touches a wall's end is blocked (the door
    corner (-0.4, 0): N from below it stays, and along the wall's line onto its end too);
    gear's Four Rooms (v1) passes through. A random walk from the start on the grid touches
    a wall's end often on v1, never with the ends closed."""
    import gymnasium

    closed, v1 = gymnasium.make("gear/FourRoomsClosedEnds-v0").unwrapped, make_env("four_rooms")
    for env, after_n, after_w in ((v1, [-0.4, 0.0], [-0.4, 0.0]), (closed, [-0.4, -0.05], [-0.35, 0.0])):
        env.reset(seed=0, options={"state": np.array([-0.4, -0.05])})
        env.step(3)  # N
        assert env.state == pytest.approx(after_n)
        env.reset(seed=0, options={"state": np.array([-0.35, 0.0])})  # in the door, on the wall's line
        env.step(5)  # W, onto the wall's end (-0.4, 0)
        assert env.state == pytest.approx(after_w)
    assert _walk_touches(closed, 6000, 0) == 0
    assert _walk_touches(make_env("four_rooms"), 6000, 0) > 50
