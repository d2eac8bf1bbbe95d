"""Benchmark: what an evaluation from rho_0 costs, 10 against 100 episodes (median of 3).

    .venv/bin/python bench/eval_cost.py four_rooms locobot

An untrained policy (the default network, sampled at temperature 1) never succeeds, so
every episode runs its whole evaluation horizon: the most an evaluation can cost.
"""

import time, sys, numpy as np, torch
torch.set_num_threads(1)
from envs import make_env
from gear_core.config import PolicyConfig
from gear_core.policy import GoalPolicy
from gear_core.evaluation import evaluate_policy
for name in sys.argv[1:] or ["four_rooms"]:
    env = make_env(name); spec = env.spec_
    lay = getattr(spec, "network_layout", None) or {}
    pol = GoalPolicy(spec.low, spec.high, spec.n_actions, PolicyConfig(), 0, **lay)
    out = []
    for n in (10, 100):
        ts = []
        for rep in range(3):
            t = time.perf_counter(); evaluate_policy(lambda: make_env(name), pol, n, np.random.default_rng(rep), temperature=1.0); ts.append(time.perf_counter() - t)
        out.append((n, sorted(ts)[1]))
    print(name, out, flush=True)
