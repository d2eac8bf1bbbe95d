"""The ``publish_policy`` task: after an evaluation, the evaluated policy as an MLflow
Model and, when it is the run's best so far, its registry version and tags.

The deployable checkpoint of a run is the evaluated one with the best lower 95% Wilson
bound of success from rho_0 (``eval_success_low``); ties go to the later one (it has
seen more data for the same evidence). Each evaluation's choice is recorded
(``records/publish-<round>.json``), so the choice is made once and a resume goes on
from it."""

from __future__ import annotations

import time

from prefect import task
from prefect.cache_policies import NO_CACHE

from infra.checkpoints import policy_to_bytes
from infra.corruption import never_retry_corruption
from infra.crash_points import crash_point
from infra.mlflow_models import PolicyModelInfo, log_policy_model, register_deployable, registered_model_name
from infra.provenance import package_versions
from tasks.context import RunContext
from tasks.models import latest_key, load_latest_policy
from tasks.records import record_name

MODEL_PACKAGES = ("torch", "numpy", "pandas", "mlflow", "gear-pipeline")


def model_requirements() -> list[str]:
    """Pinned requirements of a logged policy (the versions this process runs)."""
    return [f"{name}=={version.split('+')[0]}" for name, version in package_versions(MODEL_PACKAGES).items()]


def previous_deployable(ctx: RunContext, round_index: int) -> dict | None:
    """The deployable choice recorded by the last evaluation before ``round_index`` (any
    round may have evaluated: the last round of a budget that a resume later raised)."""
    for r in range(round_index - 1, -1, -1):  # usually found within eval_every_rounds reads
        record = ctx.store.read_record(record_name("publish", r))
        if record is not None:
            return record["deployable"]
    return None


def is_better(low: float, current: dict | None) -> bool:
    """The rule: a higher lower bound wins, a tie goes to the later evaluation."""
    return current is None or low >= float(current["eval_success_low"])


@task(name="publish_policy", cache_policy=NO_CACHE, retries=1, retry_condition_fn=never_retry_corruption)
def publish_policy(ctx: RunContext, round_index: int, env_steps: int, metrics: dict) -> dict:
    """Logs round ``round_index``'s evaluated policy as an MLflow Model; registers it
    (``gear-<env>-<method>``, aliases ``run-<run id>`` and maybe ``best``) and tags the
    run when it is the run's deployable checkpoint. Returns the recorded choice."""
    name = record_name("publish", round_index)
    done = ctx.store.read_record(name)
    if done is not None:
        return done
    started = time.perf_counter()
    policy, ck = load_latest_policy(ctx, upto_round=round_index, with_checkpoint=True)
    checkpoint = f"policy-{latest_key(ctx, 'policy', round_index)[0]:06d}.pt"
    client = ctx.mlflow
    info = PolicyModelInfo(run_id=ctx.run_id, mlflow_run_id=ctx.mlflow_run_id,
                           experiment_id=client.get_run(ctx.mlflow_run_id).info.experiment_id,
                           round_index=round_index, env_steps=int(env_steps), checkpoint=checkpoint,
                           metrics={k: float(v) for k, v in metrics.items()})
    acting = policy_to_bytes(policy, None, ctx.config.env, ctx.config.policy, int(ck["seed"]))
    model_id = log_policy_model(client, info, acting, ctx.spec.state_dim, ctx.config.eval_temperature,
                                model_requirements())
    crash_point("publish.after_model")
    low = float(metrics.get("eval_success_low", 0.0))
    deployable = previous_deployable(ctx, round_index)
    if is_better(low, deployable):
        registry = registered_model_name(ctx.config.env, ctx.config.method)
        version = register_deployable(client, registry, info, model_id)
        deployable = {"round": round_index, "env_steps": int(env_steps), "checkpoint": checkpoint,
                      "eval_success_low": low, "eval_success_rate": float(metrics.get("eval_success_rate", 0.0)),
                      "model_id": model_id, "model_uri": f"models:/{registry}/{version}"}
        for key, value in (("checkpoint", checkpoint), ("round", round_index), ("env_steps", int(env_steps)),
                           ("success_low", f"{low:.4f}"), ("model_uri", deployable["model_uri"])):
            client.set_tag(ctx.mlflow_run_id, f"gear.deployable_{key}", str(value))
    crash_point("publish.before_record")
    record = {"model_id": model_id, "deployable": deployable, "time_publish_s": time.perf_counter() - started}
    ctx.store.write_record(name, record)
    return record
