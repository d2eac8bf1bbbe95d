"""A GEAR env as a plain Gymnasium env for RL libraries: the reset-free
forward-backward task with flat observations.

Observations are the encoded (state, commanded goal) pair (``gear_core.onpolicy.
ObservationEncoder``, what the PPO policy sees); the reward is minus the oracle distance
to the commanded goal (the env's dense reward, FBRL's); an episode terminates when its
goal is reached and is truncated after ``episode_length`` steps. The first ``reset``
places the robot (its ``options`` as ``GoalEnv.reset``: ``state``); every later one
only commands the other goal (the task goal and the initial state in turn) and leaves
the robot where it is, so a library that resets after every episode trains reset-free.

The pipeline's PPO (``gear_core.onpolicy.ppo_update``) is built on this env, and any
other learner that drives a Gymnasium env can run on it directly."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.base import GoalEnv
from gear_core.onpolicy import ObservationEncoder


class GoalCommandEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, env: GoalEnv, episode_length: int | None = None) -> None:
        super().__init__()
        spec = env.spec_
        self.env = env
        self.encoder = ObservationEncoder(spec.low, spec.high, spec.periodic_dims, spec.goal_dims)
        self.observation_space = self.encoder.space
        self.action_space = env.action_space
        self.episode_length = int(episode_length or spec.episode_length)
        self.direction = 0
        self._placed = False
        self._t = 0

    def _observation(self) -> np.ndarray:
        return self.encoder(self.env.state, self.env.goal)[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if not self._placed or (options and "state" in options):
            self.env.reset(seed=seed, options={k: v for k, v in (options or {}).items() if k == "state"})
            self._placed = True
            self.direction = 0
        else:
            self.direction ^= 1  # reset-free: the robot stays, the other goal is commanded
        self.env.set_goal(self.env.forward_goal if self.direction == 0 else self.env.backward_goal)
        self._t = 0
        return self._observation(), {"direction": self.direction}

    def step(self, action):
        _, _, _, _, info = self.env.step(int(action))
        self._t += 1
        terminated = bool(info["is_success"])
        truncated = not terminated and self._t >= self.episode_length
        return (self._observation(), -float(info["oracle_distance"]), terminated, truncated,
                dict(info, direction=self.direction))
