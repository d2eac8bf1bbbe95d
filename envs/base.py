"""The interface every GEAR environment implements.

A GEAR environment is a Gymnasium env that is

* goal-conditioned: observations are dicts with ``observation`` (the full state),
  ``achieved_goal`` (the part of the state goals are compared against; here always the
  whole state) and ``desired_goal`` (the goal currently commanded);
* reset-free: ``reset()`` is called once, at the very start of a run; afterwards the
  robot stays where it is and only the commanded goal changes (``set_goal``).
  ``step`` never terminates or truncates; episode boundaries are the learner's business.

Besides the Gymnasium API each env exposes what the learner and the labellers need:
the two task goals it alternates between, a sampler of the initial-state distribution
``rho_0`` used for evaluation, a vectorised oracle distance (the synthetic human), a
success test, and top-down renders of a state and a goal for labelling pages and videos.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator

import gymnasium as gym
import numpy as np
from gymnasium import spaces


@dataclass(frozen=True)
class EnvSpec:
    """Static facts of one environment that the learner needs.

    name: registry name used on the command line (``four_rooms``).
    state_low / state_high: bounds of each state dimension (also used to normalise
        network inputs and to discretise the tabular density).
    n_actions: number of discrete actions.
    episode_length: steps of one exploration episode (a goal is commanded this long).
    eval_horizon: steps an evaluation rollout from rho_0 may take (3x episode_length).
    success_threshold: distance under which a goal counts as reached.
    stop_threshold: movement over ``stop_window`` steps under which the policy "stopped".
    density_bins: cells per state dimension for the tabular density.
    forward_goal / backward_goal: the task goal and the initial state the agent
        alternates between.
    periodic_dims: dimensions that are angles, whose low and high bounds are the same
        pose (LoCoBot's heading); networks see them as (cos, sin), so that a heading
        just under +pi and one just over -pi look alike.
    goal_dims: the dimensions of a goal that its success test reads (empty: all).
        Policies and proximity models are conditioned on these alone: a LoCoBot goal
        is a place, and a relabelled goal's heading (whatever the robot happened to
        face there) would otherwise be one more target the policy must hit.
    action_names: a short name of each action (``E``, ``rotate_cw``).
    state_names / state_units: what each state dimension is and its unit (``m``,
        ``rad``), as the env's code computes it; they name the state columns of stored
        shards (``obs_2`` of LoCoBot is ``theta`` in ``pi rad``).
    action_meanings: what each action does, one line each (``E: x +0.05``).
    direction_meanings: what the two commanded goals are (direction 0: the task goal,
        1: back to the initial state) in this env's terms.
    label_budget: the comparisons a run asks at most when its config leaves
        ``max_labels`` to the env (0: no cap), as measured for the env (bench/RESULTS.md).
    labels_per_round: the comparisons asked a round when the config leaves
        ``labels_per_round`` to the env.
    label_queries: which pairs are asked (``RunConfig.label_queries``) when the config
        leaves it to the env: ``random`` or ``ranked``.
    state_jitter: the policy's ``state_jitter`` when the config leaves it to the env
        (state units; 0: none).
    jitter_dims: the state dimensions the policy's state jitter moves (empty: all).
        LoCoBot's heading alone: a reset-free run turns in exact 30-degree steps from
        the one heading it started at, so its stored headings lie on one lattice of 12
        and an evaluation start off it is a heading the policy never saw.
    ema_decay: the policy's ``ema_decay`` (its acting average's decay per update) when
        the config leaves it to the env.
    blocked_weight: the policy's ``blocked_weight`` (the weight of its blocked-move term)
        when the config leaves it to the env.
    goal_when_reachable: gear's ``exploration.goal_when_reachable`` (the goal itself is
        commanded where the density reaches it) when the config leaves it to the env.
    density_kind: the reachability model of ``gear`` when the config does not set
        ``density.kind`` (the paper: tabular, autoregressive on Kitchen; here also
        autoregressive on LoCoBot, where it was measured steadier).
    oracles: the synthetic humans (oracle distances) the env can be built with, by the
        name a run's ``oracle`` gives, the default first (empty: one, unnamed).
    """

    name: str
    state_low: tuple[float, ...]
    state_high: tuple[float, ...]
    n_actions: int
    episode_length: int
    eval_horizon: int
    success_threshold: float
    stop_threshold: float
    density_bins: tuple[int, ...]
    forward_goal: tuple[float, ...]
    backward_goal: tuple[float, ...]
    action_names: tuple[str, ...] = field(default=())
    periodic_dims: tuple[int, ...] = field(default=())
    goal_dims: tuple[int, ...] = field(default=())
    state_names: tuple[str, ...] = field(default=())
    state_units: tuple[str, ...] = field(default=())
    action_meanings: tuple[str, ...] = field(default=())
    direction_meanings: tuple[str, ...] = field(default=())
    label_budget: int = 0
    labels_per_round: int = 100
    label_queries: str = "random"
    state_jitter: float = 0.0
    jitter_dims: tuple[int, ...] = field(default=())
    jitter_with: tuple[int, ...] = field(default=())
    ema_decay: float = 0.995
    blocked_weight: float = 1.0
    goal_when_reachable: bool = False
    density_kind: str = "tabular"
    oracles: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        d = len(self.state_low)
        for label, value in (
            ("state_high", self.state_high),
            ("density_bins", self.density_bins),
            ("forward_goal", self.forward_goal),
            ("backward_goal", self.backward_goal),
        ):
            if len(value) != d:
                raise ValueError(f"EnvSpec {self.name!r}: {label} has {len(value)} entries, state has {d}")
        if any(not 0 <= i < d for i in self.periodic_dims):
            raise ValueError(f"EnvSpec {self.name!r}: periodic_dims {self.periodic_dims} must index the {d} state dims")
        if any(not 0 <= i < d for i in self.goal_dims):
            raise ValueError(f"EnvSpec {self.name!r}: goal_dims {self.goal_dims} must index the {d} state dims")
        if any(not 0 <= i < d for i in self.jitter_dims):
            raise ValueError(f"EnvSpec {self.name!r}: jitter_dims {self.jitter_dims} must index the {d} state dims")
        if self.jitter_with and (len(self.jitter_with) != d or any(not 0 <= i < d for i in self.jitter_with)):
            raise ValueError(f"EnvSpec {self.name!r}: jitter_with {self.jitter_with} must name one of the {d} state "
                             f"dims for each of them (or be empty)")
        if self.n_actions < 2:
            raise ValueError(f"EnvSpec {self.name!r}: n_actions must be >= 2, got {self.n_actions}")
        for label, value, n in (("state_names", self.state_names, d), ("state_units", self.state_units, d),
                                ("action_names", self.action_names, self.n_actions),
                                ("action_meanings", self.action_meanings, self.n_actions),
                                ("direction_meanings", self.direction_meanings, 2)):
            if value and len(value) != n:
                raise ValueError(f"EnvSpec {self.name!r}: {label} has {len(value)} entries, accepted: {n} (or none)")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"EnvSpec {self.name!r}: ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if not (math.isfinite(self.blocked_weight) and self.blocked_weight >= 0.0):
            raise ValueError(f"EnvSpec {self.name!r}: blocked_weight must be a finite number >= 0, "
                             f"got {self.blocked_weight!r}")

    def facts(self) -> dict:
        """What a stored state, action or direction of this env means, as plain JSON
        (kept in run.json and in the Parquet metadata of every shard)."""
        d = self.state_dim
        return {
            "env": self.name,
            "state_dim": d,
            "state_names": list(self.state_names or (f"dim_{k}" for k in range(d))),
            "state_units": list(self.state_units or ("",) * d),
            "state_low": list(self.state_low),
            "state_high": list(self.state_high),
            "periodic_dims": list(self.periodic_dims),
            "goal_dims": self.goal_index.tolist(),
            "n_actions": self.n_actions,
            "action_names": list(self.action_names or (str(a) for a in range(self.n_actions))),
            "action_meanings": list(self.action_meanings),
            "direction_meanings": dict(zip(("0", "1"), self.direction_meanings)),
            "forward_goal": list(self.forward_goal),
            "backward_goal": list(self.backward_goal),
            "success_threshold": self.success_threshold,
            "episode_length": self.episode_length,
            "eval_horizon": self.eval_horizon,
        }

    @property
    def state_dim(self) -> int:
        return len(self.state_low)

    @property
    def network_layout(self) -> dict[str, tuple[int, ...]]:
        """Keyword arguments of the goal-conditioned networks (policy, proximity)."""
        return {"periodic_dims": self.periodic_dims, "goal_dims": self.goal_dims}

    @property
    def goal_index(self) -> np.ndarray:
        """Indices of the goal dimensions the success test reads."""
        return np.asarray(self.goal_dims or range(self.state_dim), dtype=np.int64)

    @property
    def jitter_index(self) -> np.ndarray:
        """Indices of the state dimensions the policy's state jitter moves."""
        return np.asarray(self.jitter_dims or range(self.state_dim), dtype=np.int64)

    @property
    def jitter_source(self) -> np.ndarray:
        """For each state dimension, the one whose jitter it takes (``jitter_with``; itself by default)."""
        return np.asarray(self.jitter_with or range(self.state_dim), dtype=np.int64)

    @property
    def low(self) -> np.ndarray:
        return np.asarray(self.state_low, dtype=np.float64)

    @property
    def high(self) -> np.ndarray:
        return np.asarray(self.state_high, dtype=np.float64)


_COMPASS = {(1, 0): "east", (1, 1): "north-east", (0, 1): "north", (-1, 1): "north-west", (-1, 0): "west",
            (-1, -1): "south-west", (0, -1): "south", (1, -1): "south-east"}


def move_meanings(names: tuple[str, ...], deltas: np.ndarray, axes: tuple[str, ...], unit: str = "",
                  what: str = "move", compass: bool = False) -> tuple[str, ...]:
    """One line per action that moves along ``axes`` by a row of ``deltas``
    (``"NE: move x +0.05, y +0.05 (north-east)"``, the compass word with ``compass``:
    +x east, +y north); an all-zero row is ``"noop: no move"``."""
    unit = f" {unit}" if unit else ""
    out = []
    for name, delta in zip(names, np.asarray(deltas, dtype=np.float64)):
        moves = [f"{axis} {v:+g}{unit}" for axis, v in zip(axes, delta) if v]
        heading = f" ({_COMPASS[tuple(int(v) for v in np.sign(delta[:2]))]})" if compass and moves else ""
        out.append(f"{name}: {what} {', '.join(moves)}{heading}" if moves else f"{name}: no move")
    return tuple(out)


class GoalEnv(gym.Env):
    """Base class: subclasses implement the physics and the task-specific pieces.

    Subclasses must set ``spec_`` (an :class:`EnvSpec`) and implement
    ``_set_state``, ``_get_state``, ``_apply_action``, ``sample_rho0``,
    ``oracle_distance`` and ``render_state``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    spec_: EnvSpec
    # the policy's jitter check (``jitter_keeps(states, actions, jittered) -> bool mask``,
    # a pure function of arrays): whether each stored move means the same from its
    # jittered state; None: every jittered state is kept (envs without state_jitter)
    jitter_keeps = None
    # the env's model of moves that go nowhere (``goes_nowhere(states, actions) -> bool
    # mask``, pure): a jittered state from which the stored move would not move the robot
    # trains the blocked-move term for it; None: no such model
    goes_nowhere = None
    # the env's model of moves into a wall in part or whole (``falls_short(states, actions)
    # -> bool mask``, pure): the move does not make the displacement its action names (it
    # slides, stops, or is clipped at the edge); None: no such model
    falls_short = None
    # the env's model of slides (``slid_moves(states, actions, jittered) -> int array``,
    # pure): for a refused jittered state, the action naming the move the stored one makes
    # from there where it ends near the stored move's end (-1: none); None: no such model
    slid_moves = None
    # the env's names for the moves stored steps made (``made_moves(states, actions,
    # next_states) -> int array``, pure): where another action than the stored one names
    # the displacement a step made (a diagonal that slid along a wall: the straight move),
    # that action, the stored one elsewhere; used with ``policy.name_made_moves``. None:
    # no such model
    made_moves = None
    # whether the teleoperation script carries on after a step it did not choose (a random
    # move in its place: ``RunConfig.demo_noise``), planning again from where the robot is
    teleop_takes_disturbances = False

    def __init__(self, render_mode: str | None = "rgb_array") -> None:
        super().__init__()
        s = self.spec_
        box = spaces.Box(low=s.low, high=s.high, dtype=np.float64)
        self.observation_space = spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = spaces.Discrete(s.n_actions)
        self.render_mode = render_mode
        self._goal = np.asarray(s.forward_goal, dtype=np.float64)

    # ---- what subclasses implement -------------------------------------------------
    def _set_state(self, state: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _get_state(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _apply_action(self, action: int) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def sample_rho0(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:  # pragma: no cover
        """States from the initial-state distribution: shape (d,) or (n, d)."""
        raise NotImplementedError

    def oracle_distance(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:  # pragma: no cover
        """Task distance between states and goals, broadcast over leading axes."""
        raise NotImplementedError

    def render_state(self, state: np.ndarray, goal: np.ndarray | None = None, size: int = 128) -> np.ndarray:  # pragma: no cover
        """An RGB uint8 (size, size, 3) top-down image of ``state`` (and ``goal``)."""
        raise NotImplementedError

    # ---- shared behaviour ------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self._get_state().copy()

    @property
    def goal(self) -> np.ndarray:
        return self._goal.copy()

    @property
    def forward_goal(self) -> np.ndarray:
        return np.asarray(self.spec_.forward_goal, dtype=np.float64)

    @property
    def backward_goal(self) -> np.ndarray:
        return np.asarray(self.spec_.backward_goal, dtype=np.float64)

    def set_goal(self, goal: np.ndarray) -> None:
        goal = np.asarray(goal, dtype=np.float64)
        if goal.shape != (self.spec_.state_dim,):
            raise ValueError(f"goal must have shape ({self.spec_.state_dim},), got {goal.shape}")
        self._goal = goal.copy()

    def is_success(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return self.oracle_distance(states, goals) < self.spec_.success_threshold

    def sample_goal_examples(self, goal: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states that reach ``goal`` by the env's own success test (VICE's goal
        examples): the goal's dimensions (``goal_dims``) uniform within
        ``success_threshold`` of it, the others uniform over the state bounds, kept
        where ``is_success`` holds."""
        spec = self.spec_
        goal = np.asarray(goal, dtype=np.float64)
        idx = spec.goal_index
        radius = spec.success_threshold
        found: list[np.ndarray] = []
        for _ in range(200):
            batch = rng.uniform(spec.low, spec.high, size=(max(4 * n, 16), spec.state_dim))
            batch[:, idx] = goal[idx] + rng.uniform(-radius, radius, size=(len(batch), len(idx)))
            batch = np.clip(batch, spec.low, spec.high)
            found.extend(batch[self.is_success(batch, np.broadcast_to(goal, batch.shape))])
            if len(found) >= n:
                return np.asarray(found[:n])
        raise RuntimeError(f"{spec.name}: found {len(found)} of {n} states within the success region of goal "
                           f"{goal.tolist()}; its success test may not be reachable there")

    def _obs(self) -> dict[str, np.ndarray]:
        s = self._get_state().astype(np.float64)
        return {"observation": s.copy(), "achieved_goal": s.copy(), "desired_goal": self._goal.copy()}

    def _info(self) -> dict:
        s = self._get_state()
        dist = float(self.oracle_distance(s, self._goal))
        return {"oracle_distance": dist, "is_success": dist < self.spec_.success_threshold}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start a run (once). ``options`` may hold ``state`` (where the robot is, e.g.
        restored from the last shard, or a rho_0 sample for evaluation) and ``goal``."""
        super().reset(seed=seed)
        options = options or {}
        state = options.get("state")
        if state is None:
            state = self.sample_rho0(self.np_random)
        self._set_state(np.asarray(state, dtype=np.float64))
        self.set_goal(options.get("goal", self.spec_.forward_goal))
        return self._obs(), self._info()

    def step(self, action):
        action = int(action)
        if not 0 <= action < self.spec_.n_actions:
            raise ValueError(f"action must be in [0, {self.spec_.n_actions}), got {action}")
        self._apply_action(action)
        info = self._info()
        reward = float(info["is_success"])
        return self._obs(), reward, False, False, info

    def render_goal(self, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """An RGB uint8 (size, size, 3) image of ``goal`` as a goal: the goal's marks with
        no robot drawn (the HIT page's first panel). This fallback draws the robot at the
        goal with the marks over it; envs that can leave the robot out override it."""
        return self.render_state(goal, goal, size)

    # What the marks in the images are, for the labelling pages' legend: (name, what it
    # looks like) pairs, e.g. ("Robot", "blue dot").
    label_legend: tuple[tuple[str, str], ...] = (("Robot", "the robot"), ("Goal", "green marks"))

    def render(self):
        return self.render_state(self._get_state(), self._goal)

    # ---- teleoperation (optional) -----------------------------------------------------
    has_teleop: bool = False

    def teleop_actions(self, direction: int) -> Iterator[int]:
        """The actions a person teleoperating the robot would take from the current
        state towards the forward goal (``direction`` 0) or back to the initial state
        (1), one at a time: the caller steps the env between them. Used to warm-start
        a run with demonstrations; envs that have such a script set ``has_teleop``."""
        raise NotImplementedError(f"env {self.spec_.name!r} has no teleoperation script")
