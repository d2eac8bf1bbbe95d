"""The ``evaluate`` task: load the round's policy checkpoint, roll it out from rho_0
commanding the task goal (EARL protocol), store every rollout
(``runs/<id>/evaluations/eval-<round>.parquet``), log the result and the checkpoints to MLflow."""

from __future__ import annotations

import time

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from gear_core.evaluation import evaluate_to_precision
from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.tracking import log_bytes
from infra.video import encode_webm, image_strip_png
from tasks.buffer import evaluation_frame
from tasks.context import RunContext, configure_torch
from tasks.models import latest_key, load_latest_policy
from tasks.records import record_name, write_metrics_record


def mode_metrics(mode: str, result) -> dict[str, float]:
    """``eval_<mode>_episodes``, ``_success_rate`` and its Wilson bounds ``_success_low`` /
    ``_success_high``: a mode evaluated beside the reported one."""
    low, high = result.success_interval
    return {f"eval_{mode}_episodes": float(len(result.success)), f"eval_{mode}_success_rate": result.success_rate,
            f"eval_{mode}_success_low": low, f"eval_{mode}_success_high": high}


@task(name="evaluate", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def evaluate(ctx: RunContext, round_index: int, env_steps: int, log_artifacts: bool = True) -> dict:
    """Evaluates round ``round_index``'s policy; an evaluation that finished before a
    crash is not run again (its recorded metrics are returned)."""
    record = record_name("evaluate", round_index)
    done = ctx.store.read_record(record) if log_artifacts else None
    if done is not None:
        return {"metrics": done["metrics"], "env_steps": env_steps}
    started = time.perf_counter()
    configure_torch()
    policy = load_latest_policy(ctx, upto_round=round_index)
    if policy is None:
        raise RuntimeError(f"no policy checkpoint up to round {round_index} in {ctx.store.base}")
    rng = np.random.default_rng(ctx.seed_for("evaluate", round_index))
    c = ctx.config
    run = lambda temperature, memory=False: evaluate_to_precision(  # noqa: E731
        ctx.make_env, policy, min(c.eval_batch, c.eval_episodes), c.eval_episodes, c.eval_half_width, rng,
        temperature=temperature, memory=memory)
    result = run(c.eval_temperature)
    metrics = result.as_metrics()
    metrics["eval_episodes"] = float(len(result.success))
    rollouts = {"greedy": result}
    if c.eval_temperature > 0:
        rollouts = {"sampled": result, "greedy": run(0.0)}
    if c.eval_memory:
        rollouts["memory"] = run(0.0, memory=True)
    for mode in ("greedy", "memory"):  # the modes logged beside the reported one
        if mode in rollouts and rollouts[mode] is not result:
            metrics.update(mode_metrics(mode, rollouts[mode]))
    if log_artifacts and not ctx.store.has_evaluation(round_index):  # a rerun after a crash wrote it already
        ctx.store.write_evaluation(round_index, evaluation_frame(ctx.run_id, round_index, env_steps, rollouts),
                                   env_steps=int(env_steps), temperature=float(ctx.config.eval_temperature))
    if log_artifacts:
        client = ctx.mlflow
        for kind in ("policy", "proximity", "density", "classifier"):
            found = latest_key(ctx, kind, upto_round=round_index)
            if found is not None:
                log_bytes(client, ctx.mlflow_run_id, ctx.store.store.get_bytes(found[1]), "checkpoints",
                          f"{kind}-{found[0]:06d}.pt")
        if ctx.config.eval_video_frames:  # MuJoCo renders cost up to 0.3 s a frame: at most this many
            env = ctx.make_env()
            goal = env.forward_goal
            traj = result.first_trajectory
            n = min(len(traj), ctx.config.eval_video_frames)
            keep = np.unique(np.linspace(0, len(traj) - 1, num=n).round().astype(int))
            frames = [env.render_state(traj[i], goal, size=128) for i in keep]
            log_bytes(client, ctx.mlflow_run_id, encode_webm(frames, fps=10), "eval_videos", f"eval-{env_steps:08d}.webm")
            log_bytes(client, ctx.mlflow_run_id, image_strip_png(frames, n=10), "eval_strips", f"eval-{env_steps:08d}.png")
    metrics["time_evaluate_s"] = time.perf_counter() - started
    if log_artifacts:  # an evaluation without artifacts is a side calculation, not the round's
        crash_point("evaluate.before_record")
        metrics = write_metrics_record(ctx.store, record, metrics)
    return {"metrics": metrics, "env_steps": env_steps}
