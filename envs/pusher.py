"""Block Pusher: a Sawyer-like finger pushes a puck around two walls (MuJoCo).

State (float64, 4): ``(hand x, hand y, puck x, puck y)`` in metres; the hand stays in
(-0.3, 0.45)-(0.3, 0.75) (GEAR's hand range), the puck on the table (centre (0, 0.6),
half-size 0.4 x 0.2) within (-0.265, 0.485)-(0.265, 0.715): the hand range shrunk by
the finger-puck contact distance, so the finger can always get behind the puck and
random pushing never traps it against the table edge (a reset-free dead end). The
state bounds of the spec are the hand range for all four entries.

Actions (9, as Four Rooms): 0 no-op, then the 8 directions counter-clockwise from +x;
the finger's target moves 0.02 along each axis the direction names (a diagonal is
0.02 on both axes). The finger is a mocap cylinder (radius 0.015), carried linearly to
its target over the 20 physics sub-steps of one action (frame skip 20, dt 2.5 ms). It
never enters a wall: a move into one slides along it (the blocked axis is dropped) or
is refused. The puck (radius 0.02, so that the GEAR reset puck clears the first wall) slides on x/y joints with damping and friction loss
standing in for table friction, and is moved only by contact with the finger.
Pushing is quasi-static: the puck's velocity is zeroed at the end of each action, so
the 4-D state is the full state, ``_set_state`` is exact and a step is a function of
(state, action) alone (solver warm start is disabled for the same reason). A push that
would squeeze the puck into a wall deeper than 5 mm is refused (the state is kept).

Oracle (the synthetic human): ``r = max(|puck - finger|, 0.05) + path(puck, goal puck)``,
``path`` the length of the shortest way the puck's centre can take round the walls (each
wall grown by the puck's radius less the 5 mm a push may press it in;
:class:`envs.occupancy.GeodesicDistance` on a 5 mm grid, exact Euclidean where the two
see each other). GEAR's code used the straight line ``|puck - goal puck|`` instead
(``PusherEnv(oracle="straight")``, :func:`pusher_oracle`): with it the puck parked between
the walls at (0.05, 0.70), 0.13 from the goal, is "closer" than the same puck pushed down
to the gap under wall 2 (0.22), though the way on leads through that gap; a person who
sees the walls answers the other way, and so does ``paths``, the default. Success when
the puck is within 0.05 of the goal's puck (the hand's goal position is not part of it).
rho_0: hand (-0.15, 0.45), puck (-0.15, 0.55), each plus uniform noise of +-0.01 per
axis (clipped into range).

Goals are the puck's place (``goal_dims`` (2, 3)): the success test reads only the puck,
and the forward goal's hand (0.16, 0.68) lies 0.02 from its puck, closer than finger and
puck can be (0.035), so no state ever has it; a policy conditioned on it would be asked
for a hand position it has never seen.

Density cells: 5 per dimension (the GEAR code's autoregressive density also discretises
each pusher dimension into 5 bins). With 12 x 6 x 12 x 6 cells about 1% of the
candidates were "reachable" after 20k steps and GEAR explored at random; with 5 per
dimension 10-25%.
"""

from __future__ import annotations

from pathlib import Path

from envs import mujoco_render  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

import mujoco
import numpy as np

from envs.base import EnvSpec, GoalEnv, move_meanings
from envs.mujoco_render import SceneRenderer
from envs.occupancy import GeodesicDistance, OccupancyGrid, circle_box_depth, inflate_boxes

XML_PATH = Path(__file__).with_name("pusher.xml")
HAND_LOW = np.array([-0.3, 0.45])
HAND_HIGH = np.array([0.3, 0.75])
PUCK_LOW = np.array([-0.265, 0.485])
PUCK_HIGH = np.array([0.265, 0.715])
STEP = 0.02
FRAME_SKIP = 20
HAND_RADIUS = 0.015
PUCK_RADIUS = 0.02
MIN_FINGER_DIST = 0.05
SUCCESS_RADIUS = 0.05
MAX_WALL_PENETRATION = 0.005
RHO0_NOISE = 0.01
ORACLES = ("paths", "straight")
PATH_GRID = 0.005  # the oracle's grid for the puck's way round the walls (m)
HAND_Z = 0.0
OFFSTAGE_XY = (5.0, 5.0)  # where finger and puck go for an image without them (outside the view)
OFFSTAGE_Z = -1.0

ACTION_NAMES = ("noop", "E", "NE", "N", "NW", "W", "SW", "S", "SE")
ACTION_DELTAS = np.array(
    [[0, 0], [1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]],
    dtype=np.float64,
) * STEP

PUSHER_SPEC = EnvSpec(
    name="pusher",
    state_low=(-0.3, 0.45, -0.3, 0.45),
    state_high=(0.3, 0.75, 0.3, 0.75),
    n_actions=9,
    episode_length=75,
    eval_horizon=225,
    success_threshold=SUCCESS_RADIUS,
    stop_threshold=0.05,
    density_bins=(5, 5, 5, 5),
    oracles=ORACLES,
    goal_dims=(2, 3),
    # the policy's state jitter (when on: ``policy.state_jitter``) moves hand and puck together
    jitter_with=(0, 1, 0, 1),
    forward_goal=(0.16, 0.68, 0.18, 0.68),
    backward_goal=(-0.15, 0.52, -0.15, 0.5),
    action_names=ACTION_NAMES,
    state_names=("hand_x", "hand_y", "puck_x", "puck_y"),
    state_units=("m", "m", "m", "m"),
    action_meanings=move_meanings(ACTION_NAMES, ACTION_DELTAS, ("x", "y"), "m", what="move the finger"),
    direction_meanings=("push the puck to the task goal (0.18, 0.68), past both walls (the hand's goal is not tested)",
                        "push the puck back to its start (-0.15, 0.5)"),
)
RESET_STATE = np.array([-0.15, 0.45, -0.15, 0.55])


def pusher_oracle(states: np.ndarray, goals: np.ndarray, puck_paths: GeodesicDistance | None = None) -> np.ndarray:
    """The pusher's distance, broadcast over leading axes: the finger's distance to the
    puck (floored at 0.05) plus the puck's to the goal's puck, along ``puck_paths`` (a
    :func:`puck_paths` model: round the walls) or, without it, in a straight line (GEAR's)."""
    states = np.asarray(states, dtype=np.float64)
    goals = np.asarray(goals, dtype=np.float64)
    finger = np.linalg.norm(states[..., 2:4] - states[..., 0:2], axis=-1)
    if puck_paths is None:
        to_goal = np.linalg.norm(states[..., 2:4] - goals[..., 2:4], axis=-1)
    else:
        to_goal = puck_paths(states[..., 2:4], goals[..., 2:4])
    return np.maximum(finger, MIN_FINGER_DIST) + to_goal


_PUCK_PATHS: dict[bytes, GeodesicDistance] = {}


def made_moves(states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> np.ndarray:
    """For each stored step, the action whose finger move (``ACTION_DELTAS``) is the one the
    step made, where that is another than the stored action: a diagonal beside a wall moves
    the finger along one axis (``PusherEnv._hand_target``), so the NE that slid up wall 1's
    face is the N it made. The stored action elsewhere: the move it names, a move clipped at
    the hand's range (no action names it), and a finger that did not move (never renamed
    the no-op, which would teach standing still)."""
    states, next_states = np.atleast_2d(states), np.atleast_2d(next_states)
    actions = np.asarray(actions, dtype=np.int64).copy()
    made = next_states[:, 0:2] - states[:, 0:2]
    gap = np.abs(made[:, None, :] - ACTION_DELTAS[None, 1:, :]).max(axis=2)  # (n, 8): the moving actions
    best = gap.argmin(axis=1)
    named = gap[np.arange(len(best)), best] < 1e-6
    rename = named & (ACTION_DELTAS[actions] != made).any(axis=1)
    actions[rename] = best[rename] + 1
    return actions


def puck_paths(walls: np.ndarray) -> GeodesicDistance:
    """Shortest-way lengths of the puck's centre over the puck's range round ``walls``
    (rows cx, cy, hx, hy), each grown by the puck's radius less the push's allowed
    penetration (so no state the env can reach lies inside one); built once per layout
    and process (a few tenths of a second)."""
    key = np.asarray(walls, dtype=np.float64).tobytes()
    if key not in _PUCK_PATHS:
        grown = inflate_boxes(walls, PUCK_RADIUS - MAX_WALL_PENETRATION)
        grid = OccupancyGrid.from_boxes(tuple(PUCK_LOW), tuple(PUCK_HIGH), PATH_GRID, grown)
        _PUCK_PATHS[key] = GeodesicDistance(grid, grown, corner_margin=PATH_GRID)
    return _PUCK_PATHS[key]


class PusherEnv(GoalEnv):
    spec_ = PUSHER_SPEC

    def __init__(self, render_mode: str | None = "rgb_array", oracle: str = "paths") -> None:
        if oracle not in ORACLES:
            raise ValueError(f"unknown pusher oracle {oracle!r}; accepted: {', '.join(ORACLES)}")
        super().__init__(render_mode=render_mode)
        self.oracle = oracle
        self.model = mujoco.MjModel.from_xml_path(str(XML_PATH))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._hand = m.body("hand").mocapid[0]
        self._ghost_puck = m.body("ghost_puck").mocapid[0]
        self._ghost_hand = m.body("ghost_hand").mocapid[0]
        self._puck_qpos = np.array([m.joint("puck_x").qposadr[0], m.joint("puck_y").qposadr[0]])
        self.walls = np.array([
            [*m.geom(name).pos[:2], *m.geom(name).size[:2]] for name in ("wall_1", "wall_2")
        ])
        self._puck_paths = puck_paths(self.walls) if oracle == "paths" else None
        self._renderer: SceneRenderer | None = None
        self._set_state(RESET_STATE)

    # ---- physics accessors ----------------------------------------------------------
    def hand_pos(self) -> np.ndarray:
        return self.data.mocap_pos[self._hand, :2].copy()

    def puck_pos(self) -> np.ndarray:
        return self.data.qpos[self._puck_qpos].copy()

    def _hand_target(self, hand: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Full move, else each axis alone, else stay; never into a wall (a hand set
        inside one by ``reset`` may move where it overlaps less, so it is never stuck)."""
        depth_now = max(float(circle_box_depth(hand, HAND_RADIUS, self.walls)), 0.0)
        for d in (delta, np.array([delta[0], 0.0]), np.array([0.0, delta[1]])):
            if not d.any():
                continue
            target = np.clip(hand + d, HAND_LOW, HAND_HIGH)
            depth = circle_box_depth(target, HAND_RADIUS, self.walls)
            if depth <= 0.0 or depth < depth_now:
                return target
        return hand.copy()

    # ---- state ----------------------------------------------------------------------
    def _set_state(self, state: np.ndarray) -> None:
        if state.shape != (4,):
            raise ValueError(f"Pusher state must have shape (4,) (hand x, y, puck x, y), got {state.shape}")
        self.data.qpos[:] = 0.0
        self.data.qvel[:] = 0.0
        self.data.qpos[self._puck_qpos] = np.clip(state[2:4], PUCK_LOW, PUCK_HIGH)
        self.data.mocap_pos[self._hand] = [*np.clip(state[0:2], HAND_LOW, HAND_HIGH), HAND_Z]
        mujoco.mj_forward(self.model, self.data)

    def _get_state(self) -> np.ndarray:
        return np.concatenate([self.hand_pos(), self.puck_pos()])

    def _apply_action(self, action: int) -> None:
        before = self._get_state()
        start = before[:2]
        target = self._hand_target(start, ACTION_DELTAS[action])
        if np.array_equal(target, start):
            return  # the finger stays: nothing can move the (resting) puck
        m, d = self.model, self.data
        for k in range(1, FRAME_SKIP + 1):
            d.mocap_pos[self._hand, :2] = start + (target - start) * (k / FRAME_SKIP)
            mujoco.mj_step(m, d)
        d.mocap_pos[self._hand, :2] = target
        d.qvel[:] = 0.0
        # project the soft joint limits' overshoot back into range
        d.qpos[self._puck_qpos] = np.clip(d.qpos[self._puck_qpos], PUCK_LOW, PUCK_HIGH)
        mujoco.mj_forward(m, d)
        if circle_box_depth(self.puck_pos(), PUCK_RADIUS, self.walls) > MAX_WALL_PENETRATION:
            self._set_state(before)

    def sample_rho0(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        shape = (4,) if n is None else (n, 4)
        out = RESET_STATE + rng.uniform(-RHO0_NOISE, RHO0_NOISE, size=shape)
        out[..., 0:2] = np.clip(out[..., 0:2], HAND_LOW, HAND_HIGH)
        return out

    # ---- the synthetic human ----------------------------------------------------------
    def oracle_distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return pusher_oracle(states, goals, self._puck_paths)

    def is_success(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64)
        goals = np.asarray(goals, dtype=np.float64)
        return np.linalg.norm(states[..., 2:4] - goals[..., 2:4], axis=-1) < SUCCESS_RADIUS

    def _info(self) -> dict:
        s = self._get_state()
        return {
            "oracle_distance": float(self.oracle_distance(s, self._goal)),
            "is_success": bool(self.is_success(s, self._goal)),
            "puck_to_goal": float(np.linalg.norm(s[2:4] - self._goal[2:4])),
            "finger_to_puck": float(np.linalg.norm(s[2:4] - s[0:2])),
        }

    @staticmethod
    def made_moves(states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        return made_moves(states, actions, next_states)  # (GoalEnv.made_moves)

    # ---- teleoperation ------------------------------------------------------------------
    has_teleop = True
    teleop_takes_disturbances = True  # the operator plans again after a move it did not choose

    def teleop_actions(self, direction: int):
        from envs.pusher_teleop import teleop_actions

        return teleop_actions(self, direction, max_steps=self.spec_.eval_horizon)

    # ---- rendering ----------------------------------------------------------------------
    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None, size: int = 128,
                     show_robot: bool = True) -> np.ndarray:
        """Top-down view; the goal's puck and hand as translucent green discs.
        ``show_robot=False`` leaves the finger and the puck out of the image."""
        saved = self._get_state()
        self._set_state(np.asarray(state, dtype=np.float64))
        if not show_robot:
            self.data.mocap_pos[self._hand] = [0.0, 0.0, OFFSTAGE_Z]
            self.data.qpos[self._puck_qpos] = OFFSTAGE_XY
        if goal is None:
            self.data.mocap_pos[self._ghost_puck] = [0.0, 0.0, -1.0]
            self.data.mocap_pos[self._ghost_hand] = [0.0, 0.0, -1.0]
        else:
            self.data.mocap_pos[self._ghost_puck] = [goal[2], goal[3], 0.0]
            self.data.mocap_pos[self._ghost_hand] = [goal[0], goal[1], 0.0]
        mujoco.mj_kinematics(self.model, self.data)
        if self._renderer is None:
            self._renderer = SceneRenderer(self.model)
        img = self._renderer.render(self.data, "top", size, size)
        self._set_state(saved)
        return img

    def render_goal(self, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The table with the goal's green discs (puck and finger) and no finger or puck."""
        return self.render_state(goal, goal, size, show_robot=False)

    label_legend = (("Robot", "blue finger pushing the red puck"),
                    ("Goal", "green discs: where the puck (larger) and the finger (smaller) should be"))
