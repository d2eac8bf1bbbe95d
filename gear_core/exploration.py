"""The reset-free exploration loop.

The robot is never reset. Episodes of ``episode_length`` steps alternate between the
forward goal (the task) and the backward goal (the initial state); an episode ends
early when its goal is reached. Within an episode, every k steps a sub-goal is chosen:

* gcsl: the episode's goal itself (no human signal);
* huge: a buffer state drawn by softmax(-d_phi(c, g)) over N candidates;
* gear: the same, but only among candidates the density says are reachable from
  where the robot is; when none is, the robot explores at random for H steps.

The policy is commanded the sub-goal. When it "stops" (moved less than the env's stop
threshold over the last ``stop_window`` steps) it takes H random actions, and the last
``stop_window - 1`` steps before the stop are not stored (the GEAR code's cut: steps
that went nowhere, e.g. turning back and forth, would otherwise be relabelled as the way
to wherever the robot went next). Steps that did not move the robot (a push straight
into a wall, the no-op) are stored when ``keep_blocked`` (off by default), cut or not, and
recognised on read by ``next_state == state`` (``relabel.remove_stationary``): they are
no way to reach another state, so they are never relabelled as one, but they teach the
policy that the move goes nowhere (``policy.train_policy``'s blocked-move term); without
them the policy never sees a blocked move and its most likely action can be exactly that
move, forever (issue 15). Off, they are not stored (the GEAR code's redundant states).

Everything the loop needs comes in as arguments (env, models, candidates, rng); it
returns the steps it took as arrays plus the carry to continue from next time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from gear_core.config import ExplorationConfig
from gear_core.parts import SUBGOAL_STRATEGIES
from gear_core.relabel import already_reached, remove_stationary
from gear_core.subgoals import sample_subgoal


class _Policy(Protocol):
    def act(self, states, goals, rng, temperature: float = 0.0) -> np.ndarray: ...


class _Proximity(Protocol):
    def distance(self, states, goals) -> np.ndarray: ...


class _Density(Protocol):
    def reachable(self, state, candidates, threshold: float) -> np.ndarray: ...


@dataclass
class ExplorerCarry:
    """What exploration continues from: which goal is commanded and the episode count."""

    direction: int = 0  # 0: forward (task) goal, 1: backward goal (initial state)
    episode: int = 0


@dataclass
class ExplorationStats:
    subgoal_choices: int = 0
    subgoals_reached: int = 0
    candidates_seen: int = 0
    candidates_reachable: int = 0
    stops: int = 0
    no_reachable: int = 0
    goals_reached: int = 0
    episodes: int = 0
    steps_taken: int = 0
    steps_stored: int = 0
    steps_blocked: int = 0  # of those stored, the steps that did not move the robot

    @staticmethod
    def total(parts: list["ExplorationStats"]) -> "ExplorationStats":
        """The counts of several collectors' explorations added up."""
        out = ExplorationStats()
        for part in parts:
            for name in out.__dataclass_fields__:
                setattr(out, name, getattr(out, name) + getattr(part, name))
        return out

    def as_metrics(self) -> dict[str, float]:
        def ratio(a, b):
            return float(a / b) if b else float("nan")

        return {
            "fraction_candidates_reachable": ratio(self.candidates_reachable, self.candidates_seen),
            "fraction_subgoals_reached": ratio(self.subgoals_reached, self.subgoal_choices),
            "stops_per_episode": ratio(self.stops, self.episodes),
            "task_goals_reached": float(self.goals_reached),
            "episodes": float(self.episodes),
            "fraction_steps_stored": ratio(self.steps_stored, self.steps_taken),
            "fraction_steps_blocked": ratio(self.steps_blocked, self.steps_taken),
        }


@dataclass
class _Recorder:
    state_dim: int
    rows: dict[str, list] = field(default_factory=lambda: {k: [] for k in (
        "state", "action", "next_state", "goal", "subgoal", "direction", "random", "teleop", "episode", "step",
        "oracle_distance", "success")})

    stalled: list[bool] = field(default_factory=list)

    def add(self, **kw) -> None:
        for k, v in kw.items():
            self.rows[k].append(v)
        self.stalled.append(False)

    def mark_stalled(self, n: int) -> None:
        """The last ``n`` steps went nowhere: they are not stored."""
        for i in range(max(0, len(self.stalled) - n), len(self.stalled)):
            self.stalled[i] = True

    def finish(self, stats: ExplorationStats, keep_blocked: bool = False) -> dict[str, np.ndarray]:
        """The steps to store: those that moved the robot and were not cut as stalled,
        and with ``keep_blocked`` every step that did not move it (``stats`` gets the
        counts)."""
        out = self.arrays()
        moved = remove_stationary(out["state"], out["next_state"])
        keep = moved & ~np.asarray(self.stalled, dtype=bool)
        if keep_blocked:
            keep |= ~moved
        stats.steps_taken = len(keep)
        stats.steps_stored = int(keep.sum())
        stats.steps_blocked = int((keep & ~moved).sum())
        return {k: v[keep] for k, v in out.items()}

    def arrays(self) -> dict[str, np.ndarray]:
        d = self.state_dim
        out = {}
        for k, v in self.rows.items():
            if k in ("state", "next_state", "goal", "subgoal"):
                out[k] = np.asarray(v, dtype=np.float64).reshape(-1, d)
            elif k in ("random", "teleop", "success"):
                out[k] = np.asarray(v, dtype=bool)
            elif k == "oracle_distance":
                out[k] = np.asarray(v, dtype=np.float64)
            else:
                out[k] = np.asarray(v, dtype=np.int64)
        return out


def choose_subgoal(strategy: str, state: np.ndarray, goal: np.ndarray, candidates: np.ndarray | None,
                   proximity: _Proximity | None, density: _Density | None, density_threshold: float,
                   config: ExplorationConfig, rng: np.random.Generator, stats: ExplorationStats,
                   goal_index: np.ndarray | None = None, success_threshold: float = 0.0) -> np.ndarray | None:
    """The sub-goal to command, or None for random exploration. ``strategy``: a sub-goal
    strategy of ``gear_core.parts.SUBGOAL_STRATEGIES`` (``task_goal``: the goal itself;
    ``proximity``: the candidate closest to it by ``proximity``; ``proximity_reachable``:
    the closest among those ``density`` says are reachable from ``state``; with
    ``config.goal_when_reachable`` the goal itself where ``density`` says it is). With
    ``config.skip_reached`` the reachable candidates exclude those already reached from
    ``state`` (``already_reached`` on ``goal_index`` within ``success_threshold``).
    When none is reachable, ``config.unreachable`` says what follows: ``random`` (None),
    ``goal`` (the goal itself) or ``proximity`` (the closest of the candidates not yet
    reached, whatever the density says: HuGE's choice)."""
    if strategy not in SUBGOAL_STRATEGIES:
        raise ValueError(f"unknown sub-goal strategy {strategy!r}; accepted: {', '.join(SUBGOAL_STRATEGIES)}")
    if strategy == "task_goal" or proximity is None or candidates is None or len(candidates) == 0:
        return goal
    if (strategy == "proximity_reachable" and density is not None and config.goal_when_reachable
            and density.reachable(state, np.atleast_2d(goal), density_threshold)[0]):
        return goal  # the closest reachable state to the goal: the goal itself
    n = min(config.n_candidates, len(candidates))
    cand = candidates[rng.integers(0, len(candidates), size=n)]
    if strategy == "proximity_reachable" and config.goal_as_candidate:
        cand = np.vstack([cand, goal[None]])
        n += 1
    dist = proximity.distance(cand, goal)
    mask = None
    unreached = np.ones(n, dtype=bool)
    if strategy == "proximity_reachable" and density is not None:
        mask = density.reachable(state, cand, density_threshold)
        if config.skip_reached:
            unreached = ~already_reached(state, cand, goal_index, success_threshold)
            mask = mask & unreached
        stats.candidates_seen += n
        stats.candidates_reachable += int(mask.sum())
    idx = sample_subgoal(dist, mask, config.temperature, rng)
    if idx is not None:
        return cand[idx]
    stats.no_reachable += 1
    if config.unreachable == "goal":
        return goal
    if config.unreachable == "proximity":
        idx = sample_subgoal(dist, unreached, config.temperature, rng)
        return None if idx is None else cand[idx]
    return None


def demonstrate(env, n_trajectories: int, carry: ExplorerCarry, max_steps: int, noise: float = 0.0,
                rng: np.random.Generator | None = None,
                ) -> tuple[dict[str, np.ndarray], ExplorerCarry, ExplorationStats]:
    """``n_trajectories`` teleoperated trajectories from wherever the env is, each
    towards the goal ``carry`` commands (the goal flips after each), at most
    ``max_steps`` steps in all. Stored like exploration (steps that did not move the
    robot are dropped), marked ``teleop``. With ``noise`` > 0 (and ``rng``), each step is
    with that probability a uniformly random action instead of the operator's (marked
    ``random``, not ``teleop``), and the operator carries on from where it left the robot
    (disturbances during demonstration, as in DART: the demos then show the way back to
    the route from beside it, not only the route)."""
    if noise and rng is None:
        raise ValueError(f"demonstrate: noise={noise} needs an rng (the random moves' stream)")
    spec = env.spec_
    rec = _Recorder(spec.state_dim)
    stats = ExplorationStats()
    carry = ExplorerCarry(carry.direction, carry.episode)
    steps = 0
    for _ in range(n_trajectories):
        if steps >= max_steps:
            break
        goal = env.forward_goal if carry.direction == 0 else env.backward_goal
        env.set_goal(goal)
        for t, action in enumerate(env.teleop_actions(carry.direction)):
            if steps >= max_steps:
                break
            s = env.state
            disturbed = bool(noise) and rng.random() < noise
            if disturbed:
                action = int(rng.integers(spec.n_actions))
            _, _, _, _, info = env.step(action)
            rec.add(state=s, action=int(action), next_state=env.state, goal=goal, subgoal=goal,
                    direction=carry.direction, random=disturbed, teleop=not disturbed, episode=carry.episode,
                    step=t, oracle_distance=info["oracle_distance"], success=info["is_success"])
            steps += 1
        stats.goals_reached += int(env.is_success(env.state, goal))
        carry.direction ^= 1
        carry.episode += 1
        stats.episodes += 1
    return rec.finish(stats), carry, stats


def explore(env, n_steps: int, strategy: str, policy: _Policy | None, proximity: _Proximity | None,
            density: _Density | None, density_threshold: float, candidates: np.ndarray | None,
            config: ExplorationConfig, rng: np.random.Generator, carry: ExplorerCarry,
            on_step=None, report_every: int = 50,
            ) -> tuple[dict[str, np.ndarray], ExplorerCarry, ExplorationStats]:
    """Runs ``n_steps`` env steps from wherever the env is. ``policy=None`` takes
    uniformly random actions (the warm start); ``strategy`` picks the sub-goals
    (``choose_subgoal``). ``on_step(steps so far)``, if given, is
    called every ``report_every`` steps (progress display)."""
    spec = env.spec_
    rec = _Recorder(spec.state_dim)
    stats = ExplorationStats()
    carry = ExplorerCarry(carry.direction, carry.episode)
    steps = 0
    episode_length = config.episode_length or spec.episode_length
    goal_index = spec.goal_index
    while steps < n_steps:
        goal = env.forward_goal if carry.direction == 0 else env.backward_goal
        env.set_goal(goal)
        history = [env.state]
        random_left = 0
        subgoal: np.ndarray | None = goal
        need_subgoal = True
        t = 0
        while t < episode_length and steps < n_steps:
            s = env.state
            if policy is not None and random_left == 0 and (need_subgoal or t % config.subgoal_every == 0):
                subgoal = choose_subgoal(strategy, s, goal, candidates, proximity, density, density_threshold,
                                         config, rng, stats, goal_index, spec.success_threshold)
                stats.subgoal_choices += 1
                need_subgoal = False
                if subgoal is None:
                    random_left = max(1, config.random_steps)
                    subgoal = goal
            if policy is None or random_left > 0 or rng.random() < config.epsilon:
                action = int(rng.integers(spec.n_actions))
                is_random = True
                random_left = max(0, random_left - 1)
            else:
                action = int(policy.act(s, subgoal, rng, temperature=config.action_temperature)[0])
                is_random = False
            _, _, _, _, info = env.step(action)
            s2 = env.state
            rec.add(state=s, action=action, next_state=s2, goal=goal, subgoal=subgoal,
                    direction=carry.direction, random=is_random, teleop=False, episode=carry.episode, step=t,
                    oracle_distance=info["oracle_distance"], success=info["is_success"])
            t += 1
            steps += 1
            if on_step is not None and steps % report_every == 0:
                on_step(steps)
            history.append(s2)
            if policy is not None and not is_random and already_reached(s2, subgoal, goal_index, spec.success_threshold):
                stats.subgoals_reached += 1  # also where the sub-goal is the task goal, reached on this step
                need_subgoal = True
            if info["is_success"]:
                stats.goals_reached += 1
                break
            if (policy is not None and random_left == 0 and len(history) > config.stop_window
                    and np.linalg.norm(history[-1 - config.stop_window] - s2) < spec.stop_threshold):
                stats.stops += 1
                if config.cut_stalled:
                    rec.mark_stalled(config.stop_window - 1)
                random_left = config.random_steps
                history = [s2]
        carry.direction ^= 1
        carry.episode += 1
        stats.episodes += 1
    return rec.finish(stats, keep_blocked=config.keep_blocked), carry, stats
