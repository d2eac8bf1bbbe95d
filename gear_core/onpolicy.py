"""The on-policy learner of the RL baselines (Human Preferences, VICE, FBRL):
stable-baselines3's PPO, fed from the project's shards and saved as the project's
checkpoints.

The policy sees the (state, commanded goal) pair as one flat observation
(``ObservationEncoder``: normalised to [-1, 1] by the env's bounds, a periodic dimension
as its cos and sin, of the goal only the dimensions its success test reads), the same
input the GCSL policy's network sees. It acts in ``collect`` (``rollout``: every step
stored, none cut or injected, so the shard is the policy's own rollout) and in
``evaluate`` (``act``, as ``GoalPolicy.act``), and each round SB3's ``PPO.train`` runs
one update on the rollouts the round collected (``ppo_update``): their log-probabilities
and values come from the policy that collected them (the previous round's checkpoint,
loaded in both tasks), their rewards from the method's reward part, computed when the
update runs, so a reward model trained this round scores this round's rollouts.

Episodes are the exploration's: the commanded goal alternates between the task goal
and the initial state, an episode ends when its goal is reached (terminal: no value
bootstrapped past it) or after ``episode_length`` steps, and a round's last step ends
one too (both truncations: their reward gets gamma * V(s', g), as SB3 does for time
limits). The robot is never reset.

Why SB3 and not a hand-written PPO: the clipped objective, GAE, advantage
normalisation (no value clipping: SB3's default, ``clip_range_vf`` unset) and their logged
diagnostics are SB3's, well tested;
what is written here is the seam (observations, rollouts as rows, the buffer filled
from them)."""

from __future__ import annotations

import contextlib
import random
import threading
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces

from gear_core.config import PPOConfig
from gear_core.networks import _split_columns, as_tensor, encode_columns
from gear_core.policy import sample_actions


class ObservationEncoder:
    """(state, goal) -> the flat float32 observation the PPO policy sees."""

    def __init__(self, state_low, state_high, periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()):
        low, high = np.asarray(state_low, dtype=np.float64), np.asarray(state_high, dtype=np.float64)
        d = len(low)
        periodic = set(int(i) for i in periodic_dims)
        self.center = torch.tensor((high + low) / 2, dtype=torch.float32)
        self.half_range = torch.tensor(np.maximum((high - low) / 2, 1e-6), dtype=torch.float32)
        self.state_columns = _split_columns(range(d), periodic)
        self.goal_columns = _split_columns(sorted(set(int(i) for i in goal_dims)) or range(d), periodic)
        self.dim = sum(len(lin) + 2 * len(per) for lin, per in (self.state_columns, self.goal_columns))

    @property
    def space(self) -> spaces.Box:
        return spaces.Box(low=-1.0, high=1.0, shape=(self.dim,), dtype=np.float32)

    def __call__(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        s = np.atleast_2d(np.asarray(states, dtype=np.float64))
        g = np.broadcast_to(np.asarray(goals, dtype=np.float64), s.shape)
        with torch.no_grad():
            parts = [encode_columns(as_tensor(s), self.center, self.half_range, self.state_columns),
                     encode_columns(as_tensor(np.ascontiguousarray(g)), self.center, self.half_range, self.goal_columns)]
        return torch.cat(parts, dim=-1).numpy().clip(-1.0, 1.0)


def policy_kwargs(config: PPOConfig) -> dict:
    """SB3's ``policy_kwargs`` of the actor-critic (the same for acting and training)."""
    hidden = [int(h) for h in config.hidden]
    return {"net_arch": {"pi": hidden, "vf": hidden}, "activation_fn": torch.nn.Tanh}


class PPOGoalPolicy:
    """SB3's ``ActorCriticPolicy`` over (state, goal) with the project's ``act``."""

    def __init__(self, state_low, state_high, n_actions: int, config: PPOConfig, seed: int,
                 periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.utils import FloatSchedule

        self.config = config
        self.n_actions = int(n_actions)
        self.encoder = ObservationEncoder(state_low, state_high, periodic_dims, goal_dims)
        self.layout = {"periodic_dims": tuple(sorted(int(i) for i in periodic_dims)),
                       "goal_dims": tuple(sorted(set(int(i) for i in goal_dims)))}
        with _global_generators_kept():  # SB3 initialises from torch's global generator: seeded here, restored after
            torch.manual_seed(int(seed))
            self.net = ActorCriticPolicy(self.encoder.space, spaces.Discrete(self.n_actions), FloatSchedule(config.lr),
                                         **policy_kwargs(config))
        self.net.set_training_mode(False)

    @torch.no_grad()
    def logits(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(self.encoder(states, goals))
        return self.net.get_distribution(obs).distribution.logits.numpy().astype(np.float64)

    def action_logits(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """The logits ``act`` chooses from (``GoalPolicy.action_logits``)."""
        return self.logits(states, goals)

    def act(self, states: np.ndarray, goals: np.ndarray, rng: np.random.Generator, temperature: float = 0.0) -> np.ndarray:
        """Actions for a batch of (state, goal): the most likely at temperature 0, else
        sampled from softmax(logits / temperature) with ``rng`` (1: PPO's own policy)."""
        return sample_actions(self.logits(states, goals), rng, temperature)

    @torch.no_grad()
    def values(self, observations: np.ndarray) -> np.ndarray:
        return self.net.predict_values(torch.as_tensor(observations)).numpy().ravel().astype(np.float64)

    def state_dict(self) -> dict:
        return self.net.state_dict()

    def load_state_dict(self, weights: dict) -> None:
        self.net.load_state_dict(weights)


@dataclass(frozen=True)
class Rollouts:
    """A round's rollouts as rows in collection order (collectors one after another).
    ``ends``: the row ends a segment (its episode, or its collector's round);
    ``terminal``: the row reached its goal (nothing is bootstrapped past it)."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    goals: np.ndarray
    rewards: np.ndarray
    ends: np.ndarray
    terminal: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.actions)
        for name in ("states", "next_states", "goals", "rewards", "ends", "terminal"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Rollouts.{name} has {len(getattr(self, name))} rows, actions {n}")
        if n and not bool(self.ends[-1]):
            raise ValueError("the last row of the rollouts must end a segment")
        if np.any(self.terminal & ~self.ends):
            raise ValueError("a terminal row must end its segment")


def segment_ends(episodes: np.ndarray, streams: np.ndarray, success: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ends, terminal) of rows ordered by stream then step: a row ends a segment when
    the next row is of another episode or stream (or there is none); it is terminal
    when it reached its goal."""
    n = len(episodes)
    ends = np.ones(n, dtype=bool)
    if n > 1:
        ends[:-1] = (np.diff(np.asarray(episodes)) != 0) | (np.diff(np.asarray(streams)) != 0)
    terminal = np.asarray(success, dtype=bool) & ends
    return ends, terminal


# SB3 seeds and draws from process-wide generators: ``PPO(seed=...)`` reseeds Python's
# ``random``, NumPy's legacy global generator and torch's, and its minibatch order comes
# from ``np.random``. Two PPO updates in threads of one process (a sweep on the threads
# runner) would share them, so each update holds this lock and gives the generators back
# as it found them; in its own process (Dask) an update is reproducible from its seed.
_GLOBAL_RNG_LOCK = threading.Lock()


@contextlib.contextmanager
def _global_generators_kept():
    with _GLOBAL_RNG_LOCK, torch.random.fork_rng():
        py_state, np_state = random.getstate(), np.random.get_state()
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)


def minus_anchored_distance(distance):
    """Human Preferences' reward from a learnt distance ``distance(states, goals)``:
    ``-(d(s', g) - d(g, g)) / std(d(s', g))`` over the rows scored together (a round's
    rollouts). Bradley-Terry fixes d only up to a constant and a scale (its loss sees
    differences of d, and they grow as the model grows confident), and both drift as
    the model is retrained. Plain ``-d`` is positive wherever d < 0, and PPO then learns
    to stay away from the goal, where the episode and its rewards end; a reward of -100
    a step (measured: d's differences reach hundreds) makes the value loss dominate the
    clipped gradient. Anchored at the goal and scaled to unit spread (the reward
    normalisation of Christiano et al. 2017, with the goal as the zero in place of the
    mean) the reward is the same for any shift or scale of d, and 0 at the goal, as
    FBRL's and VICE's are at most."""
    def reward(next_states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        d = np.asarray(distance(next_states, goals), dtype=np.float64)
        spread = float(d.std()) if d.size > 1 else 0.0
        return -(d - np.asarray(distance(goals, goals), dtype=np.float64)) / max(spread, 1e-8)
    return reward


def ppo_update(policy: PPOGoalPolicy, optimizer_state: dict | None, env, data: Rollouts, config: PPOConfig,
               seed: int) -> tuple[dict[str, float], dict]:
    """One PPO update of ``policy`` on ``data`` (rollouts of this very policy), in place.
    ``env``: a Gymnasium env with the policy's observation and action spaces (SB3's PPO
    is built on one; it is never stepped here). Returns (metrics, the optimiser's
    state, to resume the next update from)."""
    n = len(data.actions)
    if n < 2:
        raise ValueError(f"a PPO update needs at least 2 rows of rollouts, got {n}")
    with _global_generators_kept():
        return _ppo_update(policy, optimizer_state, env, data, config, seed)


def _ppo_update(policy, optimizer_state, env, data: Rollouts, config: PPOConfig, seed: int):
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    n = len(data.actions)
    with warnings.catch_warnings():  # a round's rows rarely divide by the minibatch: the last one is short, as meant
        warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
        model = PPO("MlpPolicy", env, learning_rate=config.lr, n_steps=n, batch_size=min(config.batch_size, n),
                    n_epochs=config.n_epochs, gamma=config.gamma, gae_lambda=config.gae_lambda,
                    clip_range=config.clip_range, ent_coef=config.ent_coef, vf_coef=config.vf_coef,
                    max_grad_norm=config.max_grad_norm, policy_kwargs=policy_kwargs(config), seed=int(seed),
                    device="cpu", verbose=0)
    model.policy.load_state_dict(policy.state_dict())
    if optimizer_state:
        model.policy.optimizer.load_state_dict(optimizer_state)
    # a logger that writes nothing: SB3's configure() would make an empty tempdir/SB3-<time>
    # folder at every update (tens of thousands over a long run)
    model.set_logger(Logger(folder=None, output_formats=[]))
    obs = policy.encoder(data.states, data.goals)
    next_obs = policy.encoder(data.next_states, data.goals)
    model.policy.set_training_mode(False)
    with torch.no_grad():
        obs_t = torch.as_tensor(obs)
        actions_t = torch.as_tensor(np.asarray(data.actions, dtype=np.int64))
        values, log_probs, _ = model.policy.evaluate_actions(obs_t, actions_t)
        next_values = model.policy.predict_values(torch.as_tensor(next_obs)).ravel().numpy()
    truncated = data.ends & ~data.terminal
    rewards = np.asarray(data.rewards, dtype=np.float64) + config.gamma * next_values * truncated
    starts = np.ones(n, dtype=bool)
    starts[1:] = data.ends[:-1]
    buffer = model.rollout_buffer
    buffer.reset()
    for t in range(n):
        buffer.add(obs[t:t + 1], np.asarray(data.actions[t:t + 1]), rewards[t:t + 1], starts[t:t + 1],
                   values[t:t + 1], log_probs[t:t + 1])
    buffer.compute_returns_and_advantage(last_values=torch.zeros(1), dones=np.ones(1))
    model.train()
    logged = dict(model.logger.name_to_value)
    policy.load_state_dict(model.policy.state_dict())
    policy.net.set_training_mode(False)
    metrics = {f"ppo_{key.split('/', 1)[1]}": float(value) for key, value in logged.items()
               if key.startswith("train/") and key != "train/n_updates"}
    metrics.update({"ppo_rows": float(n), "ppo_reward_mean": float(np.mean(data.rewards)),
                    "ppo_segments": float(data.ends.sum()), "ppo_terminal": float(data.terminal.sum()),
                    "ppo_return_mean": float(buffer.returns.mean())})
    return metrics, model.policy.optimizer.state_dict()


def rollout(env, n_steps: int, policy: PPOGoalPolicy, rng: np.random.Generator, carry, episode_length: int,
            on_step=None, report_every: int = 50):
    """``n_steps`` steps of ``policy`` (sampled at temperature 1: PPO's own policy) from
    wherever ``env`` is, commanding the forward and backward goal in turn (``carry``:
    an ``exploration.ExplorerCarry``), every step stored (the blocked ones too: they
    are the policy's). Returns (rows, carry, stats) as ``exploration.explore`` does."""
    from gear_core.exploration import ExplorationStats, ExplorerCarry, _Recorder

    spec = env.spec_
    rec = _Recorder(spec.state_dim)
    stats = ExplorationStats()
    carry = ExplorerCarry(carry.direction, carry.episode)
    steps = 0
    while steps < n_steps:
        goal = env.forward_goal if carry.direction == 0 else env.backward_goal
        env.set_goal(goal)
        t = 0
        reached = False
        while t < episode_length and steps < n_steps:
            s = env.state
            action = int(policy.act(s, goal, rng, temperature=1.0)[0])
            _, _, _, _, info = env.step(action)
            rec.add(state=s, action=action, next_state=env.state, goal=goal, subgoal=goal, direction=carry.direction,
                    random=False, teleop=False, episode=carry.episode, step=t,
                    oracle_distance=info["oracle_distance"], success=info["is_success"])
            t += 1
            steps += 1
            if on_step is not None and steps % report_every == 0:
                on_step(steps)
            if info["is_success"]:
                stats.goals_reached += 1
                reached = True
                break
        stats.subgoal_choices += 1  # the commanded goal is the episode's one sub-goal
        stats.subgoals_reached += int(reached)
        carry.direction ^= 1
        carry.episode += 1
        stats.episodes += 1
    return rec.finish(stats, keep_blocked=True), carry, stats
