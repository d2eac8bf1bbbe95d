"""Checkpoint evaluation from the initial-state distribution (the EARL protocol).

Each episode starts from a rho_0 sample, commands the task goal directly, acts
greedily for up to the env's evaluation horizon and stops on success. Episodes run
side by side so the policy is queried in one batch per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EvaluationResult:
    success: np.ndarray  # (episodes,) bool
    final_distance: np.ndarray  # (episodes,) oracle distance to the goal at the end
    steps: np.ndarray  # (episodes,) steps taken
    first_trajectory: np.ndarray  # (T, d) states of episode 0, for videos

    @property
    def success_rate(self) -> float:
        return float(self.success.mean())

    @property
    def mean_distance(self) -> float:
        return float(self.final_distance.mean())

    def as_metrics(self) -> dict[str, float]:
        return {"eval_success_rate": self.success_rate, "eval_mean_oracle_distance": self.mean_distance,
                "eval_mean_steps": float(self.steps.mean())}


def evaluate_policy(make_env, policy, episodes: int, rng: np.random.Generator,
                    goal: np.ndarray | None = None, temperature: float = 0.0) -> EvaluationResult:
    """Rolls the policy out from ``episodes`` rho_0 samples: greedily, or sampling
    from softmax(logits / temperature) when ``temperature`` > 0."""
    envs = [make_env() for _ in range(episodes)]
    spec = envs[0].spec_
    goal = envs[0].forward_goal if goal is None else np.asarray(goal, dtype=np.float64)
    starts = envs[0].sample_rho0(rng, episodes)
    for env, s0 in zip(envs, starts):
        env.reset(seed=int(rng.integers(2**31)), options={"state": s0, "goal": goal})
    active = np.ones(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    steps = np.zeros(episodes, dtype=np.int64)
    first = [envs[0].state]
    for _ in range(spec.eval_horizon):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        states = np.stack([envs[i].state for i in idx])
        actions = policy.act(states, np.broadcast_to(goal, states.shape), rng, temperature=temperature)
        for i, a in zip(idx, actions):
            _, _, _, _, info = envs[i].step(int(a))
            steps[i] += 1
            if i == 0:
                first.append(envs[0].state)
            if info["is_success"]:
                success[i] = True
                active[i] = False
    final = np.array([float(env.oracle_distance(env.state, goal)) for env in envs])
    return EvaluationResult(success=success, final_distance=final, steps=steps, first_trajectory=np.asarray(first))
