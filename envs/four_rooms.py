"""Four Rooms: a point mass in [-0.6, 0.6]^2 with the GEAR wall layout.

Walls (segments, zero thickness), as in the GEAR code:
(-0.6,0)-(-0.4,0), (-0.2,0)-(0.25,0), (0,0)-(0.6,0), (0,-0.6)-(0,-0.4),
(0,-0.2)-(0,0.2), (0,0.4)-(0,0.6). That leaves three doors 0.2 wide: between the two
left rooms at x in (-0.4,-0.2), and on the vertical wall at y in (-0.4,-0.2) and
(0.2,0.4). The two right rooms are not connected directly: from the start in the
bottom-right room (0.4,-0.4) to the task goal in the top-right room (0.25,0.25) the
robot goes through all four rooms, a path of about 1.5 (30 axis steps of 0.05).

Numbers chosen (documented in the README): step 0.05 per axis (a diagonal move is
0.05 along each axis), episodes of 50 steps, evaluation horizon 150 steps (3x), so
the farthest goal is reachable with room to spare. rho_0: the start (0.4,-0.4) plus
uniform noise of +-0.02 per axis. Success: Euclidean distance < 0.05. A move that
would cross a wall slides along it (the blocked axis is dropped); a move out of the
arena is clipped to its edge.

Closed ends (``FourRoomsEnv(closed_ends=True)``, ``gear/FourRoomsClosedEnds-v0``; measured,
not what ``gear run`` uses): a wall's ends are part of it, a move that touches one is blocked
like one into the wall. Here a move may pass exactly through a door's corner, which the
collection, on the 0.05 grid, does on most of its ways through a door, while evaluation
starts off the grid (rho_0's noise) and never can. Closing the ends made the argmax policy
better on the seeds that learned and the collection worse at leaving a room (two of six
seeds never reached the task goal in 30k steps; bench/RESULTS.md, "Four Rooms with closed
wall ends").
"""

from __future__ import annotations

import cv2
import numpy as np

from envs.base import EnvSpec, GoalEnv, move_meanings
from envs.geometry import (
    free_corners,
    pairwise_corner_distances,
    segments_block,
    shortest_path_lengths,
)

WALLS = np.array(
    [
        [-0.6, 0.0, -0.4, 0.0],
        [-0.2, 0.0, 0.25, 0.0],
        [0.0, 0.0, 0.6, 0.0],
        [0.0, -0.6, 0.0, -0.4],
        [0.0, -0.2, 0.0, 0.2],
        [0.0, 0.4, 0.0, 0.6],
    ],
    dtype=np.float64,
)
BOUND = 0.6
STEP = 0.05


def _sealed_at_the_edge(walls: np.ndarray, bound: float) -> np.ndarray:
    """The walls as moves and paths meet them: an end on the arena's edge is carried a
    step past it. Passing exactly through a wall's end is allowed (a door's corner), so
    without this a move along the edge went through the end of a wall that meets it:
    ``move((0.6, -0.05), N)`` reached (0.6, 0.0) and the next N (0.6, 0.05), a door that
    is not there (and the oracle's paths went through it too)."""
    sealed = walls.copy()
    for end in (slice(0, 2), slice(2, 4)):
        pts = sealed[:, end]
        on_edge = np.isclose(np.abs(pts), bound)
        pts[on_edge] = np.sign(pts[on_edge]) * (bound + STEP)
    return sealed


BLOCKING_WALLS = _sealed_at_the_edge(WALLS, BOUND)
# action 0 is the no-op, then the 8 directions counter-clockwise from east
ACTION_DELTAS = np.array(
    [[0, 0], [1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]],
    dtype=np.float64,
) * STEP
ACTION_NAMES = ("noop", "E", "NE", "N", "NW", "W", "SW", "S", "SE")

FOUR_ROOMS_SPEC = EnvSpec(
    name="four_rooms",
    state_low=(-BOUND, -BOUND),
    state_high=(BOUND, BOUND),
    n_actions=9,
    episode_length=100,
    eval_horizon=150,
    success_threshold=0.05,
    stop_threshold=0.05,
    density_bins=(24, 24),
    forward_goal=(0.25, 0.25),
    backward_goal=(0.4, -0.4),
    action_names=ACTION_NAMES,
    # a point in the plane; the arena's sides are 1.2 long, in no physical unit
    state_names=("x", "y"),
    state_units=("unitless", "unitless"),
    action_meanings=move_meanings(ACTION_NAMES, ACTION_DELTAS, ("x", "y"), compass=True),  # into a wall: slides
    direction_meanings=("towards the task goal (0.25, 0.25) in the top-right room",
                        "back to the start (0.4, -0.4) in the bottom-right room"),
    # 25 comparisons a round up to 300 reached 0.9 from rho_0 on the same seeds as 100 a
    # round without a cap, at 1.35x the steps or fewer (bench/RESULTS.md, "Four Rooms v1")
    label_budget=300,
    labels_per_round=25,
    # the stored states lie on the 0.05 grid once the robot has touched an edge, while
    # evaluation starts from rho_0's noise off it: the policy trains on states moved by up
    # to a step (bench/RESULTS.md, "Four Rooms v1": the late decline)
    state_jitter=0.05,
    # seed 1's backward episodes kept commanding a state 0.1 from the start and stalled there;
    # with the goal itself commanded where the density reaches it seeds 0-2 reach 0.9 at
    # 16k / 11k / 16k and stay at or above 0.96 (bench/RESULTS.md, "the sub-goal trap")
    goal_when_reachable=True,
    # with the slides of jittered states in the blocked-move term (policy.jitter_into_walls) the
    # argmax policy still pushed into a wall beside a door's corner on seeds 4-8; three times
    # the weight: at 0.97 or more at 30k on seeds 0, 1, 2, 4, 5 and 6 (bench/RESULTS.md, "moves
    # into a wall from jittered states")
    blocked_weight=3.0,
)
RHO0_NOISE = 0.02


class FourRoomsEnv(GoalEnv):
    spec_ = FOUR_ROOMS_SPEC

    def __init__(self, render_mode: str | None = "rgb_array", edge_gaps: bool = False,
                 closed_ends: bool = False) -> None:
        """``edge_gaps``: the dynamics before the walls were sealed at the arena's edge
        (``gear/FourRooms-v0``; kept so that data stored then can be reproduced).
        ``closed_ends``: a move that touches a wall's end is blocked (the module's
        docstring); the policy's jitter checks (``jitter_keeps``, ``goes_nowhere``,
        ``slid_moves``) follow the default walls either way."""
        super().__init__(render_mode=render_mode)
        self._pos = self.backward_goal.copy()
        self._walls = WALLS if edge_gaps else BLOCKING_WALLS
        self._closed_ends = closed_ends
        self._corners = free_corners(WALLS, BOUND)
        self._corner_dist = pairwise_corner_distances(self._corners, self._walls)

    # ---- state ----------------------------------------------------------------------
    def _set_state(self, state: np.ndarray) -> None:
        if state.shape != (2,):
            raise ValueError(f"Four Rooms state must have shape (2,), got {state.shape}")
        self._pos = np.clip(state.astype(np.float64), -BOUND, BOUND)

    def _get_state(self) -> np.ndarray:
        return self._pos

    def _apply_action(self, action: int) -> None:
        self._pos = move(self._pos, ACTION_DELTAS[action], self._walls, self._closed_ends)

    def sample_rho0(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        shape = (2,) if n is None else (n, 2)
        return self.backward_goal + rng.uniform(-RHO0_NOISE, RHO0_NOISE, size=shape)

    # ---- the synthetic human ----------------------------------------------------------
    def oracle_distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Shortest path length from each state to each goal through the doors."""
        return shortest_path_lengths(states, goals, self._walls, self._corners, self._corner_dist)

    # ---- rendering ----------------------------------------------------------------------
    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None, size: int = 128) -> np.ndarray:
        return render_top_down(np.asarray(state), None if goal is None else np.asarray(goal), size)

    def render_goal(self, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The maze with the goal's green ring and no robot."""
        return render_top_down(None, np.asarray(goal), size)

    label_legend = (("Robot", "blue dot"), ("Goal", "green ring"))

    @staticmethod
    def jitter_keeps(states: np.ndarray, actions: np.ndarray, jittered: np.ndarray) -> np.ndarray:
        return jitter_keeps(states, actions, jittered)  # the module's function (GoalEnv.jitter_keeps)

    @staticmethod
    def goes_nowhere(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return goes_nowhere(states, actions)  # (GoalEnv.goes_nowhere)

    @staticmethod
    def falls_short(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return falls_short(states, actions)  # (GoalEnv.falls_short)

    @staticmethod
    def slid_moves(states: np.ndarray, actions: np.ndarray, jittered: np.ndarray) -> np.ndarray:
        return slid_moves(states, actions, jittered)  # (GoalEnv.slid_moves)


def move(pos: np.ndarray, delta: np.ndarray, walls: np.ndarray = BLOCKING_WALLS,
         closed_ends: bool = False) -> np.ndarray:
    """One step with wall sliding: try the full move, else each axis alone, else stay.
    ``closed_ends``: a move touching a wall's end is blocked too (``FourRoomsEnv(closed_ends=True)``)."""
    for d in (delta, np.array([delta[0], 0.0]), np.array([0.0, delta[1]])):
        if not d.any():
            continue
        target = np.clip(pos + d, -BOUND, BOUND)
        if not segments_block(pos[None], target[None], walls, touching=True, closed_ends=closed_ends)[0]:
            return target
    return pos.copy()


def moves(pos: np.ndarray, deltas: np.ndarray, walls: np.ndarray = BLOCKING_WALLS,
          closed_ends: bool = False) -> np.ndarray:
    """``move`` for many positions at once: row i moves ``pos[i]`` by ``deltas[i]``."""
    pos, deltas = np.atleast_2d(np.asarray(pos, dtype=np.float64)), np.atleast_2d(np.asarray(deltas, dtype=np.float64))
    out = pos.copy()
    pending = deltas.any(axis=1)
    for d in (deltas, deltas * (1.0, 0.0), deltas * (0.0, 1.0)):
        rows = np.flatnonzero(pending & d.any(axis=1))
        if not len(rows):
            continue
        target = np.clip(pos[rows] + d[rows], -BOUND, BOUND)
        free = ~segments_block(pos[rows], target, walls, touching=True, closed_ends=closed_ends)
        out[rows[free]] = target[free]
        pending[rows[free]] = False
    return out


def jitter_keeps(states: np.ndarray, actions: np.ndarray, jittered: np.ndarray) -> np.ndarray:
    """Whether each stored move (``states[i]``, ``actions[i]``) means the same from its
    jittered state: no wall lies between the two, and the move displaces the robot by
    the same amount from both (so a state moved past a door's corner, where the stored
    move would now slide or stop, or to a wall's other side, where the way to a goal is
    another, is not trained on as if it were the stored one)."""
    states, jittered = np.atleast_2d(states), np.atleast_2d(jittered)
    deltas = ACTION_DELTAS[np.asarray(actions, dtype=np.int64)]
    same_side = ~segments_block(states, jittered, BLOCKING_WALLS, touching=True)
    same_move = np.all(np.abs((moves(states, deltas) - states) - (moves(jittered, deltas) - jittered)) < 1e-9, axis=1)
    return same_side & same_move


def goes_nowhere(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Whether each move leaves the robot where it is (into a wall, or the no-op)."""
    states = np.atleast_2d(states)
    deltas = ACTION_DELTAS[np.asarray(actions, dtype=np.int64)]
    return np.all(np.abs(moves(states, deltas) - states) < 1e-12, axis=1)


def falls_short(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Whether each move does not make the displacement its action names: it slides along
    a wall, stops at one, or is clipped at the arena's edge (a move into a wall in part or
    whole; the no-op makes its own, none)."""
    states = np.atleast_2d(states)
    deltas = ACTION_DELTAS[np.asarray(actions, dtype=np.int64)]
    return np.any(np.abs((moves(states, deltas) - states) - deltas) > 1e-12, axis=1)


def slid_moves(states: np.ndarray, actions: np.ndarray, jittered: np.ndarray) -> np.ndarray:
    """For each stored move (``states[i]``, ``actions[i]``), the action that names the move
    it makes from its jittered state, where that move is another than the stored state's
    (it slides along a wall there, or no longer slides) and still ends near the stored
    move's end: no wall between the two ends, nor between the two states, and the ends no
    farther apart than the two states are. -1 elsewhere: the same move from both, a move
    that goes nowhere (``goes_nowhere``), one clipped at the arena's edge (no action names
    it), or one ending elsewhere. Beside a wall the diagonal that slid is trained as the
    straight move it made, so the policy's mode there is a move that does what it says."""
    states, jittered = np.atleast_2d(states), np.atleast_2d(jittered)
    actions = np.asarray(actions, dtype=np.int64)
    deltas = ACTION_DELTAS[actions]
    stored_end, end = moves(states, deltas), moves(jittered, deltas)
    made = end - jittered
    names = np.all(np.abs(made[:, None, :] - ACTION_DELTAS[None]) < 1e-9, axis=2)  # (n, actions)
    named, action = names.any(axis=1), names.argmax(axis=1)
    other = np.any(np.abs(made - (stored_end - states)) >= 1e-9, axis=1)
    near = (np.abs(end - stored_end).max(axis=1) <= np.abs(jittered - states).max(axis=1) + 1e-9)
    apart = (segments_block(states, jittered, BLOCKING_WALLS, touching=True)
             | segments_block(stored_end, end, BLOCKING_WALLS, touching=True))
    return np.where(named & (action != 0) & other & near & ~apart, action, -1)


def _marks(size: int) -> tuple[int, int, int]:
    """(robot radius, goal ring radius, line thickness) in pixels for an image of ``size``."""
    thick = max(1, size // 64)
    robot = max(3, size // 22)
    return robot, robot + 2 + thick, thick


def _margin(size: int) -> int:
    """Pixels between the image's edge and the arena's: a robot or a goal ring on the
    arena's edge is drawn whole inside the image."""
    _, ring, thick = _marks(size)
    return ring + thick + 1


def _to_px(xy: np.ndarray, size: int) -> tuple[int, int]:
    m = _margin(size)
    span = size - 1 - 2 * m
    u = m + (xy[0] + BOUND) / (2 * BOUND) * span
    v = m + (BOUND - xy[1]) / (2 * BOUND) * span
    return int(round(u)), int(round(v))


def render_top_down(state: np.ndarray | None, goal: np.ndarray | None, size: int = 128) -> np.ndarray:
    """White floor, black walls, the robot (``state``; None draws none) as a blue dot and
    the goal as a green ring. The arena sits inside a grey margin wide enough that a
    robot or goal on its edge is drawn whole."""
    img = np.full((size, size, 3), 200, dtype=np.uint8)
    robot, ring, thick = _marks(size)
    corner_lo, corner_hi = _to_px(np.array([-BOUND, BOUND]), size), _to_px(np.array([BOUND, -BOUND]), size)
    cv2.rectangle(img, corner_lo, corner_hi, (245, 245, 245), -1)
    for x0, y0, x1, y1 in WALLS:
        cv2.line(img, _to_px(np.array([x0, y0]), size), _to_px(np.array([x1, y1]), size), (20, 20, 20), thick + 1)
    cv2.rectangle(img, corner_lo, corner_hi, (20, 20, 20), thick + 1)
    if goal is not None:
        cv2.circle(img, _to_px(goal, size), ring, (30, 170, 30), thick + 1, lineType=cv2.LINE_AA)
    if state is not None:
        cv2.circle(img, _to_px(state, size), robot, (40, 60, 220), -1, lineType=cv2.LINE_AA)
    return img
