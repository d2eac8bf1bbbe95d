"""Kitchen: a Franka arm opens and closes a hinged microwave door (MuJoCo).

Assets: the Franka Panda and the microwave of the Franka kitchen as shipped by the
``gymnasium-robotics`` package (D4RL's kitchen). The scene is assembled from its
``kitchen_env_model.xml`` with ``mujoco.MjSpec``: the kettle, oven, cabinets, counters
and back wall are removed, and the microwave is turned to face the robot (yaw 0
instead of 0.3) in front of it, so that axis-aligned moves can hook its handle.

Two models are compiled from that spec:

* the physics model has no arm: the end-effector is a mocap fingertip (a capsule of
  radius 1 cm and length 4 cm along x, the Franka's finger tips held sideways) that
  collides with the microwave door and handle; ``step`` simulates only the fingertip
  and the door;
* the render model keeps the Franka; for an image its joints are posed by damped
  least-squares inverse kinematics (position only, from the asset's home pose) so
  that its finger tips sit at the state's end-effector position. The arm never
  touches the physics, which keeps ``step`` fast and the 4-D state the full state.
  (The rendered fingers may overlap the handle while hooking it: the physics finger
  is the small capsule.)

State (float64, 4): ``(ee x, ee y, ee z, microwave joint angle)``; the angle lies in
[-1.1, 0] (0 closed, negative open). The end-effector stays in a box in
front of the microwave whose far side (y = 0.639) is the slot between the closed
door's handle and the door, so the fingertip can hook the handle but never enters the
microwave's (static) cabinet.

Actions (7): 0 no-op, then +x, -x, +y, -y, +z, -z; each moves the fingertip 0.025 m,
carried linearly over 25 physics sub-steps (dt 2 ms). The door moves only through
contact (its joint has the asset's damping and friction loss); motion is quasi-static:
joint velocity is zeroed after each action and the solver's warm start is off, so a
step is a function of (state, action) alone and ``_set_state`` is exact.

The door stop (``gear/Kitchen-v1``): the asset lets the door swing to -2.094 rad, but past
about -1.1 rad no fingertip move anywhere in the box turns it back (the handle's hook
leaves the box, and the door's front face can only be pushed from outside it; every
lattice position and move checked at -1.15, -1.25 and -1.35 rad: none closes it by any
amount; at -0.9 to -1.1 pushes at the box's -x side close it by 0.015-0.02 rad a step).
A reset-free run that swung the door that far was stuck for good: in one the door went to
-1.25 rad at ~11k steps and every later stored step had it past -0.7 with the fingertip
0.4-0.7 m from the handle (bench/RESULTS.md, "Kitchen"). So the joint's range is
``DOOR_RANGE`` = [-1.1, 0], a stop as on a real microwave's hinge, and every state can be
undone from inside the box. ``door_stop=False`` (``gear/Kitchen-v0``) is the asset's range,
kept to reproduce data stored before.

Task: open the door to -0.75 rad (forward goal; the end-effector at the hook point of
the handle at that angle) and close it again (backward goal: the start pose, door 0).

Oracle (GEAR): with ``e = |goal angle - angle|``: if ``e < 0.1``:
``|ee - goal ee| + e``; else ``|ee - hook(angle)| + 1 + e`` (``hook`` is the slot behind
the handle at the current door angle). The end-effector box's diagonal is 0.87 m, so
every state within the tolerance (distance < 0.97) ranks closer than every state outside
it (> 1.1), and outside it moving the door towards the goal still lowers the distance.
Success: oracle < 0.15 (door within 0.15 rad and the arm near the goal's position).
Why the arm is not simulated (D4RL welds a mocap body to a dynamic Franka): with joint
dynamics the arm's 9 joint angles and velocities would be hidden state, so the 4-D
state could neither be set exactly nor determine the next step, and 9 more dofs with
mesh collisions would cost several times the step time.
rho_0: the start pose plus uniform noise of +-0.005 m per axis, door closed.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
from pathlib import Path

from envs import mujoco_render  # noqa: F401  (sets MUJOCO_GL before mujoco loads)

import mujoco
import numpy as np

from envs.base import EnvSpec, GoalEnv, move_meanings
from envs.mujoco_render import SceneRenderer

STEP = 0.025
FRAME_SKIP = 25
FINGER_RADIUS = 0.01
FINGER_HALF_LENGTH = 0.02
ASSET_RANGE = (-2.094, 0.0)  # the asset's microwave joint range (gear/Kitchen-v0)
DOOR_RANGE = (-1.1, 0.0)  # with the door stop (gear/Kitchen-v1, the default): see the module text
JOINT_RANGE = DOOR_RANGE
OPEN_ANGLE = -0.75
JOINT_TOLERANCE = 0.1
BONUS = 1.0
RHO0_NOISE = 0.005
# the closed handle at world (0.1, 0.6, 1.75); the microwave body origin follows
MICROWAVE_POS = np.array([-0.03, 0.884, 1.558])
HINGE_LOCAL = np.array([-0.345, -0.176, 0.192])  # door joint in the microwave frame (asset)
HOOK_DOOR = np.array([0.475, -0.069])  # slot behind the handle, door frame (asset geometry)
HINGE = MICROWAVE_POS + HINGE_LOCAL
EE_LOW = np.array([-0.25, 0.25, 1.6])
EE_HIGH = np.array([0.45, HINGE[1] + HOOK_DOOR[1], 1.95])
START_EE = np.array([0.3, EE_HIGH[1] - 8 * STEP, 1.75 + 4 * STEP])

ACTION_NAMES = ("noop", "+x", "-x", "+y", "-y", "+z", "-z")
ACTION_DELTAS = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
) * STEP


def hook_point(angle: np.ndarray) -> np.ndarray:
    """World position (..., 3) of the slot behind the handle at door angle(s) (...)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    x = HINGE[0] + c * HOOK_DOOR[0] - s * HOOK_DOOR[1]
    y = HINGE[1] + s * HOOK_DOOR[0] + c * HOOK_DOOR[1]
    return np.stack([x, y, np.full_like(x, HINGE[2])], axis=-1)


OPEN_EE = np.clip(hook_point(np.array(OPEN_ANGLE)), EE_LOW, EE_HIGH)

KITCHEN_SPEC = EnvSpec(
    name="kitchen",
    state_low=(*EE_LOW, JOINT_RANGE[0]),
    state_high=(*EE_HIGH, JOINT_RANGE[1]),
    n_actions=7,
    episode_length=100,
    eval_horizon=300,
    success_threshold=0.15,
    stop_threshold=0.05,
    density_bins=(14, 8, 7, 10),
    density_kind="autoregressive",  # the paper's Kitchen variant (issue 10)
    forward_goal=(*OPEN_EE, OPEN_ANGLE),
    backward_goal=(*START_EE, 0.0),
    action_names=ACTION_NAMES,
    state_names=("ee_x", "ee_y", "ee_z", "microwave_angle"),
    state_units=("m", "m", "m", "rad"),  # the door angle: 0 closed, negative open
    action_meanings=move_meanings(ACTION_NAMES, ACTION_DELTAS, ("x", "y", "z"), "m", what="move the fingertip"),
    direction_meanings=(f"open the microwave door to {OPEN_ANGLE:g} rad (the fingertip at the handle's hook point)",
                        "close the door (0 rad) and bring the fingertip back to its start pose"),
)
KITCHEN_V0_SPEC = dataclasses.replace(KITCHEN_SPEC, state_low=(*EE_LOW, ASSET_RANGE[0]))


def kitchen_oracle(states: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """GEAR's kitchen distance, broadcast over leading axes."""
    states = np.asarray(states, dtype=np.float64)
    goals = np.asarray(goals, dtype=np.float64)
    err = np.abs(goals[..., 3] - states[..., 3])
    near = np.linalg.norm(states[..., :3] - goals[..., :3], axis=-1) + err
    far = np.linalg.norm(states[..., :3] - hook_point(states[..., 3]), axis=-1) + BONUS + err
    return np.where(err < JOINT_TOLERANCE, near, far)


def kitchen_assets_dir() -> Path:
    """The Franka kitchen assets inside the installed gymnasium-robotics package."""
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or found.origin is None:
        raise ImportError(
            "the kitchen env needs the Franka kitchen assets of gymnasium-robotics: "
            "pip install gymnasium-robotics"
        )
    return Path(found.origin).parent / "envs" / "assets" / "kitchen_franka" / "kitchen_assets"


def _look_at_quat(pos: np.ndarray, target: np.ndarray) -> list[float]:
    """Quaternion of a camera at ``pos`` looking at ``target`` (MuJoCo cameras look
    along their -z axis, image up is +y)."""
    fwd = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([right, up, -fwd]).ravel())
    return quat.tolist()


def _prune_unused_assets(spec: mujoco.MjSpec) -> None:
    """Drop the meshes, materials and textures of the removed kitchen items (and the
    skybox): they would be compiled and uploaded to every GL context for nothing."""
    used_meshes = {g.meshname for g in spec.geoms if g.meshname}
    used_materials = {g.material for g in spec.geoms if g.material}
    for mesh in list(spec.meshes):
        if mesh.name not in used_meshes:
            spec.delete(mesh)
    for mat in list(spec.materials):
        if mat.name not in used_materials:
            spec.delete(mat)
    used_textures = {t for mat in spec.materials for t in mat.textures if t}
    for tex in list(spec.textures):
        if tex.name not in used_textures:
            spec.delete(tex)


def build_spec(with_arm: bool, door_range: tuple[float, float] = DOOR_RANGE) -> mujoco.MjSpec:
    """The microwave scene; with the Franka for rendering, without it for physics.
    ``door_range``: the microwave joint's range (the door stop)."""
    spec = mujoco.MjSpec.from_file(str(kitchen_assets_dir() / "kitchen_env_model.xml"))
    spec.joint("microwave").range = list(door_range)
    for name in ("kettle", "counters1", "oven", "backwall", "slidecabinet", "hingecabinet"):
        spec.delete(spec.body(name))
    for key in list(spec.keys):
        spec.delete(key)
    spec.body("desk").pos = [0.0, 0.0, 0.0]
    microwave = spec.body("microwave")
    microwave.pos = MICROWAVE_POS.tolist()
    microwave.alt.euler = [0.0, 0.0, 0.0]
    spec.option.timestep = 0.002
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 640
    spec.visual.quality.shadowsize = 0  # the asset's 4096 shadow map and 8x multisampling
    spec.visual.quality.offsamples = 2  # make every GL context slow to create
    world = spec.worldbody
    counter = world.add_geom()
    counter.type = mujoco.mjtGeom.mjGEOM_BOX
    counter.pos = [MICROWAVE_POS[0], MICROWAVE_POS[1], MICROWAVE_POS[2] - 0.3]
    counter.size = [0.6, 0.35, 0.3]
    counter.rgba = [0.55, 0.5, 0.45, 1.0]
    counter.contype = 0
    counter.conaffinity = 0

    finger = world.add_body(name="fingertip", mocap=True, pos=START_EE.tolist())
    tip = finger.add_geom(name="fingertip")
    tip.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    tip.fromto = [-FINGER_HALF_LENGTH, 0.0, 0.0, FINGER_HALF_LENGTH, 0.0, 0.0]
    tip.size = [FINGER_RADIUS, 0.0, 0.0]
    tip.contype = 1
    tip.conaffinity = 0
    tip.rgba = [0.2, 0.35, 0.9, 0.0 if with_arm else 1.0]
    ghost_tip = world.add_body(name="ghost_tip", mocap=True, pos=[0.0, 0.0, -5.0])
    g = ghost_tip.add_geom(name="ghost_tip")
    g.type = mujoco.mjtGeom.mjGEOM_SPHERE
    g.size = [0.03, 0.0, 0.0]
    g.rgba = [0.1, 0.85, 0.2, 0.5]
    g.contype = g.conaffinity = 0
    ghost_door = world.add_body(name="ghost_door", mocap=True, pos=[0.0, 0.0, -5.0])
    gd = ghost_door.add_geom(name="ghost_door")
    gd.type = mujoco.mjtGeom.mjGEOM_BOX
    gd.pos = [0.259, -0.026, 0.0]
    gd.size = [0.259, 0.024, 0.185]
    gd.rgba = [0.1, 0.85, 0.2, 0.35]
    gd.contype = gd.conaffinity = 0

    cam_pos = np.array([-0.95, -0.05, 2.45])
    cam = world.add_camera(name="view", pos=cam_pos.tolist())
    cam.quat = _look_at_quat(cam_pos, np.array([-0.05, 0.55, 1.72]))
    cam.fovy = 55.0

    if with_arm:
        link7 = spec.body("panda0_link7")
        link7.add_site(name="fingertip_site", pos=[0.0, 0.0, 0.255])
    else:
        spec.delete(spec.body("panda0_link0").parent)
        for act in list(spec.actuators):
            spec.delete(act)
    _prune_unused_assets(spec)
    return spec


_ARM_HOME = np.array([0.16, -1.76, 1.84, -2.51, 0.36, 0.79, 1.55])  # asset keyframe


class FrankaPoser:
    """Poses the render model's arm so its finger tips reach a point (for images only)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.site = model.site("fingertip_site").id
        self.arm_dofs = np.array([model.joint(f"robot:panda0_joint{i}").dofadr[0] for i in range(1, 8)])
        self.arm_qpos = np.array([model.joint(f"robot:panda0_joint{i}").qposadr[0] for i in range(1, 8)])
        self.low = model.jnt_range[[model.joint(f"robot:panda0_joint{i}").id for i in range(1, 8)], 0]
        self.high = model.jnt_range[[model.joint(f"robot:panda0_joint{i}").id for i in range(1, 8)], 1]

    def pose(self, target: np.ndarray, iters: int = 300) -> float:
        """Sets the arm joints, starting from the asset's home pose every time (so an
        image depends on the state alone); returns the final position error (m)."""
        m, d = self.model, self.data
        q = _ARM_HOME.copy()
        jacp = np.zeros((3, m.nv))
        err_pos = np.inf
        for _ in range(iters):
            d.qpos[self.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err_pos_vec = target - d.site_xpos[self.site]
            err_pos = float(np.linalg.norm(err_pos_vec))
            if err_pos < 1e-4:
                break
            mujoco.mj_jacSite(m, d, jacp, None, self.site)
            jac = jacp[:, self.arm_dofs]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(3), err_pos_vec)
            norm = np.linalg.norm(dq)
            if norm > 0.2:
                dq *= 0.2 / norm
            q = np.clip(q + dq, self.low, self.high)
        d.qpos[self.arm_qpos] = q
        return err_pos


@functools.lru_cache(maxsize=4)
def compiled_model(with_arm: bool, door_range: tuple[float, float] = DOOR_RANGE) -> mujoco.MjModel:
    """The compiled scene, once per process (loading the meshes takes most of a second).
    Envs share it read-only; each has its own ``MjData``."""
    return build_spec(with_arm, door_range).compile()


class KitchenEnv(GoalEnv):
    spec_ = KITCHEN_SPEC

    def __init__(self, render_mode: str | None = "rgb_array", door_stop: bool = True) -> None:
        """``door_stop=False``: the asset's door range, without the stop at -1.1 rad
        (``gear/Kitchen-v0``; kept so that data stored then can be reproduced)."""
        if not door_stop:
            self.spec_ = KITCHEN_V0_SPEC
        super().__init__(render_mode=render_mode)
        self.door_range = DOOR_RANGE if door_stop else ASSET_RANGE
        self.model = compiled_model(with_arm=False, door_range=self.door_range)
        self.data = mujoco.MjData(self.model)
        self._tip = self.model.body("fingertip").mocapid[0]
        self._door_q = self.model.joint("microwave").qposadr[0]
        self._render_model: mujoco.MjModel | None = None
        self._set_state(self.backward_goal)

    # ---- physics accessors ----------------------------------------------------------
    def ee_pos(self) -> np.ndarray:
        return self.data.mocap_pos[self._tip].copy()

    def door_angle(self) -> float:
        return float(self.data.qpos[self._door_q])

    def handle_pos(self) -> np.ndarray:
        return self.data.site("microhandle_site").xpos.copy()

    # ---- state ----------------------------------------------------------------------
    def _set_state(self, state: np.ndarray) -> None:
        if state.shape != (4,):
            raise ValueError(f"Kitchen state must have shape (4,) (ee x, y, z, door angle), got {state.shape}")
        self.data.qpos[:] = 0.0
        self.data.qvel[:] = 0.0
        self.data.qpos[self._door_q] = np.clip(state[3], *self.door_range)
        self.data.mocap_pos[self._tip] = np.clip(state[:3], EE_LOW, EE_HIGH)
        mujoco.mj_forward(self.model, self.data)

    def _get_state(self) -> np.ndarray:
        return np.append(self.ee_pos(), self.door_angle())

    def _apply_action(self, action: int) -> None:
        start = self.ee_pos()
        target = np.clip(start + ACTION_DELTAS[action], EE_LOW, EE_HIGH)
        if np.array_equal(target, start):
            return
        m, d = self.model, self.data
        for k in range(1, FRAME_SKIP + 1):
            d.mocap_pos[self._tip] = start + (target - start) * (k / FRAME_SKIP)
            mujoco.mj_step(m, d)
        d.mocap_pos[self._tip] = target
        d.qvel[:] = 0.0
        d.qpos[self._door_q] = np.clip(d.qpos[self._door_q], *self.door_range)
        mujoco.mj_forward(m, d)

    def sample_rho0(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        shape = (4,) if n is None else (n, 4)
        out = np.broadcast_to(self.backward_goal, shape).copy()
        out[..., :3] += rng.uniform(-RHO0_NOISE, RHO0_NOISE, size=(*shape[:-1], 3))
        out[..., :3] = np.clip(out[..., :3], EE_LOW, EE_HIGH)
        return out

    # ---- the synthetic human ----------------------------------------------------------
    def oracle_distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return kitchen_oracle(states, goals)

    # ---- teleoperation ------------------------------------------------------------------
    has_teleop = True

    def teleop_actions(self, direction: int):
        from envs.kitchen_teleop import teleop_actions

        return teleop_actions(self, direction, max_steps=self.spec_.eval_horizon)

    # ---- rendering ----------------------------------------------------------------------
    def _ensure_render_model(self) -> None:
        if self._render_model is None:
            self._render_model = compiled_model(with_arm=True, door_range=self.door_range)
            self._render_data = mujoco.MjData(self._render_model)
            self._poser = FrankaPoser(self._render_model, self._render_data)
            self._renderer = SceneRenderer(self._render_model)

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None, size: int = 128) -> np.ndarray:
        """The arm and microwave at ``state``; the goal's door as a translucent green
        slab and the goal's end-effector position as a green sphere."""
        self._ensure_render_model()
        m, d = self._render_model, self._render_data
        state = np.asarray(state, dtype=np.float64)
        d.qpos[m.joint("microwave").qposadr[0]] = np.clip(state[3], *self.door_range)
        d.mocap_pos[m.body("fingertip").mocapid[0]] = state[:3]
        ghost_tip = m.body("ghost_tip").mocapid[0]
        ghost_door = m.body("ghost_door").mocapid[0]
        if goal is None:
            d.mocap_pos[ghost_tip] = [0.0, 0.0, -5.0]
            d.mocap_pos[ghost_door] = [0.0, 0.0, -5.0]
        else:
            d.mocap_pos[ghost_tip] = goal[:3]
            d.mocap_pos[ghost_door] = HINGE
            d.mocap_quat[ghost_door] = [np.cos(goal[3] / 2), 0.0, 0.0, np.sin(goal[3] / 2)]
        self._poser.pose(state[:3])
        mujoco.mj_kinematics(m, d)
        return self._renderer.render(d, "view", size, size)

    # the goal image is the base class's: the arm posed at the goal, the ghosts over it
    label_legend = (("Robot", "the arm's finger tips and the microwave door"),
                    ("Goal", "green slab: the door's goal angle; green sphere: where the finger tips should be"))
