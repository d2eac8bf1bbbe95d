"""Checkpoint evaluation from the initial-state distribution (the EARL protocol).

Each episode starts from a rho_0 sample, commands the task goal directly, acts
greedily (or sampled at a temperature, or greedily with a memory of the moves tried) for
up to the env's evaluation horizon and stops on success. Episodes run side by side so
the policy is queried in one batch per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gear_core.policy import MoveMemory

# the decimals to which the memory mode compares states (as loop-erased relabelling does):
# exact revisits, as on Four Rooms' grid or a pusher whose finger moved back untouched
MEMORY_DECIMALS = 6
Z_95 = 1.959963984540054  # the standard normal's 97.5% quantile: two-sided 95%


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% by default): unlike the normal
    approximation it stays inside [0, 1] and is not empty at 0 or n successes
    (10 of 10 gives [0.72, 1.0])."""
    if n <= 0:
        raise ValueError(f"a success rate needs at least one episode, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # the bound is exactly 0 (1) there
    return low, 1.0 if successes == n else min(1.0, centre + half)


@dataclass(frozen=True)
class EvaluationResult:
    """Every rollout of an evaluation: per episode e, ``trajectories[e]`` holds its
    states (steps[e] + 1, d) from the rho_0 sample on, ``actions[e]`` (steps[e],) the
    actions taken in them, ``distances[e]`` and ``reached[e]`` (steps[e] + 1,) each
    state's oracle distance to ``goal`` and whether it passed the success test."""

    success: np.ndarray  # (episodes,) bool
    final_distance: np.ndarray  # (episodes,) oracle distance to the goal at the end
    steps: np.ndarray  # (episodes,) steps taken
    goal: np.ndarray  # (d,) the goal commanded
    trajectories: tuple[np.ndarray, ...]
    actions: tuple[np.ndarray, ...]
    distances: tuple[np.ndarray, ...]
    reached: tuple[np.ndarray, ...]

    @property
    def first_trajectory(self) -> np.ndarray:
        """(T, d) states of episode 0, for videos."""
        return self.trajectories[0]

    @property
    def success_rate(self) -> float:
        return float(self.success.mean())

    @property
    def mean_distance(self) -> float:
        return float(self.final_distance.mean())

    @property
    def success_interval(self) -> tuple[float, float]:
        """The 95% Wilson interval of the success rate."""
        return wilson_interval(int(self.success.sum()), len(self.success))

    def as_metrics(self, prefix: str = "eval_") -> dict[str, float]:
        low, high = self.success_interval
        return {f"{prefix}success_rate": self.success_rate, f"{prefix}success_low": low, f"{prefix}success_high": high,
                f"{prefix}mean_oracle_distance": self.mean_distance, f"{prefix}mean_steps": float(self.steps.mean())}


def merge_results(results: list[EvaluationResult]) -> EvaluationResult:
    """The episodes of several evaluations of one policy and goal as one."""
    if len(results) == 1:
        return results[0]
    cat = lambda name: np.concatenate([getattr(r, name) for r in results])  # noqa: E731
    joined = lambda name: tuple(x for r in results for x in getattr(r, name))  # noqa: E731
    return EvaluationResult(success=cat("success"), final_distance=cat("final_distance"), steps=cat("steps"),
                            goal=results[0].goal, trajectories=joined("trajectories"), actions=joined("actions"),
                            distances=joined("distances"), reached=joined("reached"))


def evaluate_to_precision(make_env, policy, batch: int, max_episodes: int, target_half_width: float,
                          rng: np.random.Generator, goal: np.ndarray | None = None,
                          temperature: float = 0.0, memory: bool = False) -> EvaluationResult:
    """Batches of ``batch`` episodes from rho_0 until the success rate's 95% Wilson
    interval is at most +-``target_half_width`` or ``max_episodes`` have run (the last
    batch cut to fit). ``batch`` = ``max_episodes`` is a fixed-size evaluation (the
    paper's: 10). The envs of the first batch serve the later ones."""
    if batch <= 0 or max_episodes < batch:
        raise ValueError(f"need 0 < batch ({batch}) <= max_episodes ({max_episodes})")
    pool = [make_env() for _ in range(batch)]
    results: list[EvaluationResult] = []
    n = successes = 0
    while True:
        envs = iter(pool)
        results.append(evaluate_policy(lambda: next(envs), policy, min(batch, max_episodes - n), rng, goal=goal,
                                       temperature=temperature, memory=memory))
        n += len(results[-1].success)
        successes += int(results[-1].success.sum())
        low, high = wilson_interval(successes, n)
        if n >= max_episodes or (high - low) / 2 <= target_half_width:
            return merge_results(results)


def evaluate_policy(make_env, policy, episodes: int, rng: np.random.Generator,
                    goal: np.ndarray | None = None, temperature: float = 0.0, memory: bool = False) -> EvaluationResult:
    """Rolls the policy out from ``episodes`` rho_0 samples: greedily, or sampling
    from softmax(logits / temperature) when ``temperature`` > 0. With ``memory`` (greedy
    only; the policy's ``action_logits``), each episode remembers the moves it took from
    each state it was in (states to ``MEMORY_DECIMALS``) and takes, from a state it is in
    again, the most likely move not taken from it yet: a push that went nowhere, or a
    loop's way round, is not taken again (all taken: the most likely)."""
    if memory and temperature > 0:
        raise ValueError(f"the memory mode is greedy: temperature must be 0, got {temperature}")
    envs = [make_env() for _ in range(episodes)]
    spec = envs[0].spec_
    goal = envs[0].forward_goal if goal is None else np.asarray(goal, dtype=np.float64)
    starts = envs[0].sample_rho0(rng, episodes)
    visited: list[list[np.ndarray]] = []
    distances: list[list[float]] = []
    reached: list[list[bool]] = []
    for env, s0 in zip(envs, starts):
        _, info = env.reset(seed=int(rng.integers(2**31)), options={"state": s0, "goal": goal})
        visited.append([env.state])
        distances.append([info["oracle_distance"]])
        reached.append([bool(info["is_success"])])
    taken: list[list[int]] = [[] for _ in range(episodes)]
    memories = [MoveMemory(spec.n_actions, MEMORY_DECIMALS) for _ in range(episodes)] if memory else []
    active = np.ones(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    steps = np.zeros(episodes, dtype=np.int64)
    for _ in range(spec.eval_horizon):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        states = np.stack([envs[i].state for i in idx])
        goals = np.broadcast_to(goal, states.shape)
        if memory:
            logits = policy.action_logits(states, goals)
            actions = [memories[i].choose(row, s) for i, row, s in zip(idx, logits, states)]
        else:
            actions = policy.act(states, goals, rng, temperature=temperature)
        for i, a in zip(idx, actions):
            _, _, _, _, info = envs[i].step(int(a))
            steps[i] += 1
            taken[i].append(int(a))
            visited[i].append(envs[i].state)
            distances[i].append(info["oracle_distance"])
            reached[i].append(bool(info["is_success"]))
            if info["is_success"]:
                success[i] = True
                active[i] = False
    final = np.array([float(env.oracle_distance(env.state, goal)) for env in envs])
    return EvaluationResult(
        success=success, final_distance=final, steps=steps, goal=goal.copy(),
        trajectories=tuple(np.asarray(v, dtype=np.float64) for v in visited),
        actions=tuple(np.asarray(a, dtype=np.int64) for a in taken),
        distances=tuple(np.asarray(d, dtype=np.float64) for d in distances),
        reached=tuple(np.asarray(r, dtype=bool) for r in reached))
