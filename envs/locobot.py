"""LoCoBot navigation: a differential-drive robot in a furnished room (MuJoCo).

State (float64, 3): ``(x, y, theta)`` with x in [-3, 3], y in [-2, 2] metres and
``theta = yaw / pi`` in (-1, 1] (the GEAR code's "yaw / 180" with yaw in degrees),
so the task goal ``(-2.25, 1.25, 0.5)`` faces +y.

Actions: 0 rotate clockwise 30 deg, 1 rotate counter-clockwise 30 deg, 2 forward 0.25 m,
3 no-op. The robot is a cylinder of radius 0.18 on slide-x, slide-y and hinge-yaw joints
moved kinematically: a forward move is swept in 2 cm sub-moves, each checked for
contacts with the furniture and walls by MuJoCo's collision detection; at the first
contact the position is bisected down to 1 mm, so the robot stops just short of
contact (within 1 mm) and never enters furniture. A free forward move goes exactly
0.25 m along the heading. Rotations never collide (the footprint is a disc). A robot
set into a colliding pose (by ``reset``) may leave with a forward move that ends free. No
dynamics are integrated during ``step``: the state is exactly the pose, which makes
``_set_state`` exact and ``step`` a function of the state alone.

Oracle distance: the shortest collision-free path of the robot centre from state to
goal in (x, y) (heading ignored, as the success test is on position only), among the
obstacles grown by the robot radius (less 1 cm, so a robot resting against furniture
is in free space): the exact Euclidean distance where the straight segment is clear,
else a straight leg from the goal to a box corner it sees plus that corner's Dijkstra
field on a 0.05 m grid (8-connected; fields precomputed once), see
:class:`envs.occupancy.GeodesicDistance`. Success within 0.25 m.

rho_0: the start (2, -1) plus uniform noise of +-0.05 m in x and y, heading uniform in
(1, 29) deg. Rotations are exact multiples of 30 deg, so every heading the robot can
reach is ``k * 30 deg + theta_0`` and falls strictly inside one of the density's 6
heading bins of 60 deg (their edges are multiples of 60 deg): a heading is never split
between two bins by noise around an edge. The density's cells are 0.5 x 0.5 m x 60 deg
(12 x 8 x 6): with the finer 30 x 20 x 12 cells, 18k steps of data left about 1% of the
candidates "reachable" and GEAR explored at random nearly all the time.

Networks see the heading as (cos, sin) (``periodic_dims``) and a goal as its (x, y)
alone (``goal_dims``): success and the oracle ignore the heading.
"""

from __future__ import annotations

from pathlib import Path

from envs import mujoco_render  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

import mujoco
import numpy as np

from envs.base import EnvSpec, GoalEnv
from envs.mujoco_render import SceneRenderer
from envs.occupancy import GeodesicDistance, OccupancyGrid, circle_box_depth, inflate_boxes

XML_PATH = Path(__file__).with_name("locobot.xml")
ARENA_LOW = (-3.0, -2.0)
ARENA_HIGH = (3.0, 2.0)
ROBOT_RADIUS = 0.18
FORWARD_STEP = 0.25
TURN_STEP = 1.0 / 6.0  # 30 degrees in units of pi
SWEEP_STEP = 0.02
CONTACT_TOLERANCE = 1e-3
GRID_RESOLUTION = 0.05
ORACLE_SLACK = 0.01
OFFSTAGE_XY = (40.0, 40.0)  # where the robot stands for an image without it (outside every view)
MARKER_Z = 0.705  # top face of the two markers
MARKER_OFFSET = 0.1  # red marker this far ahead of the centre, blue this far behind
RHO0_NOISE = 0.05
RHO0_HEADING = (1.0 / 180.0, 29.0 / 180.0)  # theta range of rho_0 (1 to 29 deg)

ACTION_NAMES = ("rotate_cw", "rotate_ccw", "forward", "noop")
ROTATE_CW, ROTATE_CCW, FORWARD, NOOP = range(4)

LOCOBOT_SPEC = EnvSpec(
    name="locobot",
    state_low=(ARENA_LOW[0], ARENA_LOW[1], -1.0),
    state_high=(ARENA_HIGH[0], ARENA_HIGH[1], 1.0),
    n_actions=4,
    episode_length=40,
    eval_horizon=120,
    success_threshold=0.25,
    stop_threshold=0.25,
    density_bins=(12, 8, 6),
    # the paper uses the table here; measured on 3 seeds at 54k (bench/RESULTS.md, "LoCoBot: the
    # autoregressive density beside the tabular one") the autoregressive density reaches 0.9 on
    # all of them and stays at or above 0.83, the table on one, which then falls to 0.00
    density_kind="autoregressive",
    # 40 comparisons a round up to 1,000, asked about the states the proximity model ranks
    # closest: 0.9 from rho_0 on 3 of 3 seeds (29k / 11k / 23k steps), where uniform pairs
    # reached it on two of three with 1,000 labels asked 40 or 100 a round, and 100 a round
    # without a cap (5,400 labels by 54k) at 37k / 29k / 23k (bench/RESULTS.md, "LoCoBot:
    # 1,000 labels")
    labels_per_round=40,
    label_budget=1000,
    label_queries="ranked",
    # the acting policy averages over more than a round here: with 0.999 seeds 0-2 reach 0.9
    # at 23k / 21k / 23k and stay at or above 0.93 / 0.94 / 0.86 to 54k (100 episodes), where
    # 0.995 dipped to 0.77 on seed 0 (bench/RESULTS.md, "A slower average for the acting policy")
    ema_decay=0.999,
    # the policy's state jitter (when on: ``policy.state_jitter``) turns the heading alone
    jitter_dims=(2,),
    forward_goal=(-2.25, 1.25, 0.5),
    backward_goal=(2.0, -1.0, 0.0),
    action_names=ACTION_NAMES,
    periodic_dims=(2,),
    goal_dims=(0, 1),
    state_names=("x", "y", "theta"),
    state_units=("m", "m", "pi rad"),  # theta = yaw / pi in (-1, 1]; 0 faces +x, 0.5 faces +y
    action_meanings=(
        f"rotate_cw: turn clockwise by {TURN_STEP * 180:g} deg (theta -{TURN_STEP:.4g})",
        f"rotate_ccw: turn counter-clockwise by {TURN_STEP * 180:g} deg (theta +{TURN_STEP:.4g})",
        f"forward: drive {FORWARD_STEP:g} m along the heading (stops {CONTACT_TOLERANCE * 1000:g} mm short of a contact)",
        "noop: no move",
    ),
    direction_meanings=("towards the task goal (-2.25, 1.25) across the room (position only; its theta 0.5 faces +y)",
                        "back to the start (2, -1)"),
)


def wrap_theta(theta: np.ndarray | float) -> np.ndarray:
    """Heading in units of pi wrapped to (-1, 1]; values already in range are returned
    unchanged (bit for bit), so a stored state round-trips exactly."""
    theta = np.asarray(theta, dtype=np.float64)
    wrapped = 1.0 - np.mod(1.0 - theta, 2.0)
    return np.where((theta > -1.0) & (theta <= 1.0), theta, wrapped)


def obstacle_boxes(model: mujoco.MjModel) -> np.ndarray:
    """Footprints (cx, cy, hx, hy) of the geoms named ``furn_*`` and ``wall_*``."""
    rows = []
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith(("furn_", "wall_")):
            if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
                raise ValueError(f"obstacle {name} must be a box")
            rows.append([*model.geom_pos[g][:2], *model.geom_size[g][:2]])
    return np.asarray(rows, dtype=np.float64)


_GEODESICS: dict[bytes, GeodesicDistance] = {}


def _geodesic_for(boxes: np.ndarray) -> GeodesicDistance:
    """The oracle's distance model of a layout, built once per process (its corner
    fields take about half a second) and shared by every env of that layout."""
    key = boxes.tobytes()
    if key not in _GEODESICS:
        inflated = inflate_boxes(boxes, ROBOT_RADIUS - ORACLE_SLACK)
        grid = OccupancyGrid.from_boxes(ARENA_LOW, ARENA_HIGH, GRID_RESOLUTION, inflated)
        _GEODESICS[key] = GeodesicDistance(grid, inflated)
    return _GEODESICS[key]


_LAYOUT: list[np.ndarray] = []


def layout_boxes() -> np.ndarray:
    """The obstacle footprints of ``locobot.xml`` (:func:`obstacle_boxes`), read once per process."""
    if not _LAYOUT:
        _LAYOUT.append(obstacle_boxes(mujoco.MjModel.from_xml_path(str(XML_PATH))))
    return _LAYOUT[0]


def disc_hits(xy: np.ndarray) -> np.ndarray:
    """Whether the robot's footprint (a disc of ROBOT_RADIUS) centred at each ``xy`` (..., 2)
    overlaps an obstacle: the plane's view of the contact ``LocobotEnv`` asks MuJoCo for
    (its base is an upright cylinder, the obstacles upright boxes)."""
    return circle_box_depth(xy, ROBOT_RADIUS, layout_boxes()) > 0.0


def forward_points(states: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(n, k, 2): the centre of each state's robot after driving each of ``distances`` (k)
    along its heading."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    heading = np.pi * states[:, 2]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return states[:, None, :2] + direction[:, None, :] * np.asarray(distances, dtype=np.float64)[None, :, None]


def forward_is_full(states: np.ndarray) -> np.ndarray:
    """Whether ``forward`` from each state drives its whole FORWARD_STEP: the robot starts
    free and none of the sweep's sub-step poses (``LocobotEnv._sweep_forward``'s) touches
    an obstacle."""
    n_sub = int(np.ceil(FORWARD_STEP / SWEEP_STEP))
    ts = FORWARD_STEP * np.arange(0, n_sub + 1) / n_sub
    return ~disc_hits(forward_points(states, ts)).any(axis=1)


def goes_nowhere(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Whether each move leaves the robot where it is, to the sweep's contact tolerance: the
    no-op, and ``forward`` from a free pose facing an obstacle within CONTACT_TOLERANCE (the
    turns always turn)."""
    states, actions = np.atleast_2d(states), np.asarray(actions, dtype=np.int64)
    ahead = forward_points(states, np.array([0.0, CONTACT_TOLERANCE]))
    hits = disc_hits(ahead)
    blocked_forward = ~hits[:, 0] & hits[:, 1]
    return (actions == NOOP) | ((actions == FORWARD) & blocked_forward)


def jitter_keeps(states: np.ndarray, actions: np.ndarray, jittered: np.ndarray) -> np.ndarray:
    """Whether each stored move means the same from its jittered state (a turned heading, or
    a moved place): the turns and the no-op do what they did; a ``forward`` is kept where it
    drives its whole step from both (from the jittered heading it may run into a wall the
    stored one passed, or stop short elsewhere)."""
    actions = np.asarray(actions, dtype=np.int64)
    keep = actions != FORWARD
    rows = np.flatnonzero(~keep)
    if len(rows):
        states, jittered = np.atleast_2d(states), np.atleast_2d(jittered)
        keep[rows] = forward_is_full(states[rows]) & forward_is_full(jittered[rows])
    return keep


class LocobotEnv(GoalEnv):
    spec_ = LOCOBOT_SPEC

    # the policy's jitter checks (GoalEnv.jitter_keeps, GoalEnv.goes_nowhere): the module's functions
    jitter_keeps = staticmethod(jitter_keeps)
    goes_nowhere = staticmethod(goes_nowhere)

    def __init__(self, render_mode: str | None = "rgb_array") -> None:
        super().__init__(render_mode=render_mode)
        self.model = mujoco.MjModel.from_xml_path(str(XML_PATH))
        self.data = mujoco.MjData(self.model)
        self._robot_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "robot_base")
        self._ghost = self.model.body("ghost").mocapid[0]
        self.boxes = obstacle_boxes(self.model)
        # configuration-space obstacles: the boxes grown by the robot radius, less 1 cm of
        # slack so that a robot stopped 1 mm short of contact is still in free space
        self.geodesic = _geodesic_for(self.boxes)
        self.grid = self.geodesic.grid
        self._renderer: SceneRenderer | None = None
        self._set_state(self.backward_goal)

    # ---- physics accessors ----------------------------------------------------------
    def _pose_collides(self, x: float, y: float) -> bool:
        self.data.qpos[0] = x
        self.data.qpos[1] = y
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_collision(self.model, self.data)
        return self.data.ncon > 0

    def collides(self, state: np.ndarray) -> bool:
        """Whether the robot at ``state`` touches furniture or a wall (state restored)."""
        saved = self.data.qpos.copy()
        hit = self._pose_collides(float(state[0]), float(state[1]))
        self.data.qpos[:] = saved
        mujoco.mj_kinematics(self.model, self.data)
        return hit

    # ---- state ----------------------------------------------------------------------
    def _set_state(self, state: np.ndarray) -> None:
        if state.shape != (3,):
            raise ValueError(f"LoCoBot state must have shape (3,) (x, y, theta), got {state.shape}")
        x = float(np.clip(state[0], ARENA_LOW[0], ARENA_HIGH[0]))
        y = float(np.clip(state[1], ARENA_LOW[1], ARENA_HIGH[1]))
        theta = float(wrap_theta(state[2]))
        self._state = np.array([x, y, theta])
        self.data.qpos[:] = [x, y, np.pi * theta]
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _get_state(self) -> np.ndarray:
        return self._state

    def _apply_action(self, action: int) -> None:
        x, y, theta = self._state
        if action == ROTATE_CW:
            theta = float(wrap_theta(theta - TURN_STEP))
        elif action == ROTATE_CCW:
            theta = float(wrap_theta(theta + TURN_STEP))
        elif action == FORWARD:
            x, y = self._sweep_forward(x, y, theta)
        self._state = np.array([x, y, theta])
        self.data.qpos[:] = [x, y, np.pi * theta]
        mujoco.mj_kinematics(self.model, self.data)

    def _sweep_forward(self, x: float, y: float, theta: float) -> tuple[float, float]:
        """Move up to FORWARD_STEP along the heading; stop just short of a contact."""
        c, s = np.cos(np.pi * theta), np.sin(np.pi * theta)
        if self._pose_collides(x, y):
            # started in contact (a state set from outside): a move that ends free is
            # allowed, so such a state is never a trap
            tx, ty = x + c * FORWARD_STEP, y + s * FORWARD_STEP
            return (x, y) if self._pose_collides(tx, ty) else (tx, ty)
        n_sub = int(np.ceil(FORWARD_STEP / SWEEP_STEP))
        free_t = 0.0
        for k in range(1, n_sub + 1):
            t = FORWARD_STEP * k / n_sub
            if self._pose_collides(x + c * t, y + s * t):
                lo, hi = free_t, t
                while hi - lo > CONTACT_TOLERANCE:
                    mid = 0.5 * (lo + hi)
                    if self._pose_collides(x + c * mid, y + s * mid):
                        hi = mid
                    else:
                        lo = mid
                free_t = lo
                break
            free_t = t
        if free_t == FORWARD_STEP:
            return x + c * FORWARD_STEP, y + s * FORWARD_STEP
        return x + c * free_t, y + s * free_t

    def sample_rho0(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        shape = (3,) if n is None else (n, 3)
        out = np.empty(shape)
        out[..., :2] = self.backward_goal[:2] + rng.uniform(-RHO0_NOISE, RHO0_NOISE, size=(*shape[:-1], 2))
        out[..., 2] = rng.uniform(*RHO0_HEADING, size=shape[:-1])
        return out

    def sample_free_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Uniform collision-free poses (x, y at centres of free grid cells where the
        robot touches nothing, any heading)."""
        free = np.argwhere(self.grid.free)
        out = np.empty((0, 3))
        while len(out) < n:
            cells = free[rng.integers(len(free), size=n)]
            xy = self.grid.cell_centre(cells)
            theta = wrap_theta(rng.uniform(-1.0, 1.0, size=n))
            poses = np.column_stack([xy, theta])
            ok = np.array([not self.collides(p) for p in poses])
            out = np.concatenate([out, poses[ok]])
        return out[:n]

    # ---- the synthetic human ----------------------------------------------------------
    def oracle_distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Shortest collision-free path length in (x, y) from states to goals (broadcast)."""
        states = np.asarray(states, dtype=np.float64)
        goals = np.asarray(goals, dtype=np.float64)
        return self.geodesic(states[..., :2], goals[..., :2])

    # ---- rendering ----------------------------------------------------------------------
    def _scene_renderer(self) -> SceneRenderer:
        if self._renderer is None:
            self._renderer = SceneRenderer(self.model)
        return self._renderer

    def render_camera(self, state: np.ndarray, goal: np.ndarray | None, camera: str,
                      width: int, height: int, show_robot: bool = True) -> np.ndarray:
        """The scene at ``state`` (goal as a translucent green ghost) from ``camera``;
        ``show_robot=False`` moves the robot out of every camera's view for the image."""
        saved = self._state.copy()
        self._set_state(np.asarray(state, dtype=np.float64))
        if not show_robot:
            self.data.qpos[:2] = OFFSTAGE_XY
        if goal is None:
            self.data.mocap_pos[self._ghost] = [0.0, 0.0, -5.0]
        else:
            yaw = np.pi * float(goal[2])
            self.data.mocap_pos[self._ghost] = [goal[0], goal[1], 0.0]
            self.data.mocap_quat[self._ghost] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        mujoco.mj_kinematics(self.model, self.data)
        img = self._scene_renderer().render(self.data, camera, width, height)
        self._set_state(saved)
        return img

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None, size: int = 128) -> np.ndarray:
        return self.render_camera(state, goal, "top", size, size)

    def render_goal(self, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The room with the goal's green ghost and no robot."""
        return self.render_camera(goal, goal, "top", size, size, show_robot=False)

    label_legend = (("Robot", "grey disc with a red and a blue marker"),
                    ("Goal", "green disc; its dark bar points where the robot should face"))
