"""Environment step rates, single process, printed as a markdown table.

For each env: steps per second with random actions (policy excluded), with the project's
policy acting every step (``GoalPolicy``: Fourier features and the 400-600-600-300 MLP of
the default config, the env's input layout, a sampled action; one torch thread), and the
raw ``mujoco.mj_step`` rate of the env's physics model (n/a for Four Rooms). Each number
is the median of ``--repeats`` runs.

    python bench/env_speed.py [--steps 2000] [--repeats 5] [--envs four_rooms locobot ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from envs import GoalEnv, make_env  # noqa: E402
from gear_core.config import PolicyConfig  # noqa: E402
from gear_core.policy import GoalPolicy  # noqa: E402

ENVS = ("four_rooms", "locobot", "pusher", "kitchen")


def rate_random(env: GoalEnv, steps: int, rng: np.random.Generator) -> float:
    env.reset(seed=0)
    actions = rng.integers(env.spec_.n_actions, size=steps)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def rate_with_policy(env: GoalEnv, steps: int, policy: GoalPolicy, rng: np.random.Generator) -> float:
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = int(policy.act(obs["observation"], obs["desired_goal"], rng, temperature=1.0)[0])
        obs, *_ = env.step(a)
    return steps / (time.perf_counter() - t0)


def rate_mj_step(env: GoalEnv, steps: int) -> float | None:
    model = getattr(env, "model", None)
    if model is None:
        return None
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = env.data.qpos
    data.mocap_pos[:] = env.data.mocap_pos
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="env steps per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs per number (median)")
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    rows = []
    for name in args.envs:
        env = make_env(name)
        spec = env.spec_
        policy = GoalPolicy(spec.low, spec.high, spec.n_actions, PolicyConfig(), 0, **spec.network_layout).eval()
        rate_random(env, 200, rng)  # warm-up (lazy caches, first contacts)
        random_rates = [rate_random(env, args.steps, rng) for _ in range(args.repeats)]
        policy_rates = [rate_with_policy(env, args.steps, policy, rng) for _ in range(args.repeats)]
        mj = [rate_mj_step(env, 10 * args.steps) for _ in range(args.repeats)]
        rows.append((name, float(np.median(random_rates)), float(np.median(policy_rates)),
                     None if mj[0] is None else float(np.median(mj))))
    print(f"steps={args.steps} repeats={args.repeats} torch threads=1 (median of runs)\n")
    print("| env | env steps/s (random actions) | env steps/s (with the GEAR policy acting) | raw mj_step/s |")
    print("|---|---:|---:|---:|")
    for name, r, p, m in rows:
        mj = "n/a" if m is None else f"{m:,.0f}"
        print(f"| {name} | {r:,.0f} | {p:,.0f} | {mj} |")


if __name__ == "__main__":
    main()
