"""The autonomous run: a Prefect flow that runs the GEAR DAG round after round.

Each round::

    collect(r, 0..N-1) --> train_density(r)                             (gear)
                       --> label_request(r) --> harvest_labels(r) --> train_proximity(r)   (gear, huge,
                                                                                  human-preferences)
                       --> train_classifier(r)                          (vice)
                       --> train_policy(r) --> evaluate(r) --> publish_policy(r)   (every few rounds)

(an RL baseline's ``train_policy``, a PPO update, waits for its reward model of the
round: ``train_proximity`` or ``train_classifier``),
                       --> collect(r+1, 0..N-1)        (with collect_ahead, beside round r's training)

One ``collect`` task per collector (robot), each writing shard (r, collector).

Round 0 is the warm start: the teleoperated demos (``demos``) and random exploration
seed the buffer, then every model is
trained on it. Progress lives in storage (shards, checkpoints, records, run.json) and
MLflow, so killing the flow at any moment and starting it again with the same
``run_id`` continues the same run, exactly once:

* one MLflow run per run id (a start killed before run.json finds its MLflow run by
  the ``gear.run_id`` tag);
* a task that finished before the kill is skipped and returns the metrics it recorded,
  so the round logs what an uninterrupted run logs;
* a round's metrics are recorded before they are logged, with their timestamp, and
  logged again only if MLflow lacks them: every (key, step) once;
* the robot continues where its last shard left it, nothing collected or counted twice.

A resume first reads the files the next rounds need (``tasks.preflight``): a corrupt
one stops it with a line naming the file, before anything is changed.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
import uuid
from dataclasses import replace

from prefect import flow, get_run_logger

from flows.overrides import apply_overrides
from gear_core.config import RunConfig
from infra.blob_store import open_store
from infra.crash_points import crash_point
from infra.progress import report_phase, report_progress
from infra.provenance import packages_text, provenance_tags
from infra.shards import RunStore
from infra.tracking import (
    client_for,
    default_artifact_root,
    default_tracking_uri,
    ensure_experiment,
    log_bytes,
    log_metrics,
    log_success_curve,
    logged_at_step,
    start_run,
    ui_command,
)
from tasks.collect import collect, collection_metrics, steps_through_round
from tasks.context import RunContext
from tasks.evaluate import evaluate
from tasks.labels import (check_label_settings, harvest_labels, harvest_metrics, label_metrics, label_request,
                          label_trouble_metrics, mturk_hit_ids)
from tasks.preflight import check_run_files
from tasks.publish import publish_policy
from tasks.records import record_name
from tasks.train import train_density, train_policy, train_proximity
from tasks.train_onpolicy import train_classifier


def build_config(env: str, method: str, labeler: str, steps: int, seed: int, overrides: dict | None) -> RunConfig:
    """A RunConfig from flow parameters; ``overrides`` sets any other field, at any
    depth, with a dotted key (``{"policy.updates_per_round": 100}``,
    ``{"policy.network.hidden": [64, 64]}``), typed (``flows.overrides``)."""
    from envs import available_envs, env_made_moves, env_spec, has_teleop, takes_disturbances, teleop_envs

    if env not in available_envs():
        raise ValueError(f"unknown env {env!r}; accepted: {', '.join(available_envs())}")
    config = apply_overrides(RunConfig(env=env, method=method, labeler=labeler, steps=steps, seed=seed), overrides)
    spec = env_spec(env)
    if not any(k == "density.kind" or k == "density" for k in (overrides or {})) and spec.density_kind != config.density.kind:
        config = replace(config, density=replace(config.density, kind=spec.density_kind))  # the env's choice
    state_dim = spec.state_dim
    if config.oracle and config.oracle not in spec.oracles:
        raise ValueError(f"oracle={config.oracle!r}: env {env!r} accepts "
                         f"{', '.join(spec.oracles) if spec.oracles else 'none (it has one; leave oracle empty)'}")
    if config.demos and not has_teleop(env):
        raise ValueError(f"demos={config.demos}: env {env!r} has no teleoperation script; "
                         f"envs that take demos: {', '.join(teleop_envs()) or 'none'}")
    if config.demo_noise and not (config.demos and takes_disturbances(env)):
        raise ValueError(f"demo_noise={config.demo_noise} needs demos > 0 on an env whose teleoperation script "
                         f"plans again after a disturbance; envs that take it: "
                         f"{', '.join(n for n in teleop_envs() if takes_disturbances(n)) or 'none'}")
    if config.policy.name_made_moves and env_made_moves(env) is None:
        raise ValueError(f"policy.name_made_moves=true: env {env!r} has no model of the moves its steps make; "
                         f"envs that take it: {', '.join(n for n in available_envs() if env_made_moves(n)) or 'none'}")
    if config.policy.demo_fraction and not config.demos:
        raise ValueError(f"policy.demo_fraction={config.policy.demo_fraction} needs demos > 0 "
                         "(the share of each batch drawn from the teleoperated demos)")
    if config.density.bins and len(config.density.bins) != state_dim:
        raise ValueError(f"density.bins {config.density.bins} must give one count per state dimension "
                         f"of {env} ({state_dim}), or be empty for the env's own")
    if config.uses_density:  # the reachability part refuses what cannot fit the env
        from gear_core.parts import reachability_part

        try:
            reachability_part(config.reachability).check(env_spec(env), config.density)
        except ValueError as exc:
            raise ValueError(f"{env}: {exc}") from None
    return config


def resumed_config(stored: RunConfig, config: RunConfig, run_id: str, overridden: tuple[str, ...]) -> RunConfig:
    """The stored config of run ``run_id`` with the given step budget; a changed
    env/method/labeler/seed or ``overridden`` field is refused."""
    for field in ("env", "method", "labeler", "seed"):
        if getattr(stored, field) != getattr(config, field):
            raise ValueError(f"run {run_id!r} exists with {field}={getattr(stored, field)!r}, "
                             f"not {getattr(config, field)!r}; resume it with the same {field} or pick a new run id")
    given, kept = config.to_params(), stored.to_params()

    def under(params: dict, key: str) -> dict:  # a key names a value or a whole nested config
        return {k: v for k, v in params.items() if k == key or k.startswith(key + ".")}

    changed = [k for k in overridden if k != "steps" and under(given, k) != under(kept, k)]
    if changed:
        def shown(params: dict, key: str) -> str:
            found = under(params, key)
            return found.get(key, str(found))

        raise ValueError(f"run {run_id!r} exists with " + ", ".join(f"{k}={shown(kept, k)}" for k in changed)
                         + ", not " + ", ".join(shown(given, k) for k in changed)
                         + "; a resumed run keeps its config: drop these overrides or pick a new run id")
    return replace(stored, steps=config.steps)  # a resumed run may be given a larger budget


def check_resumable(data_dir: str, run_id: str | None, tracking_uri: str | None = None,
                    s3_endpoint_url: str | None = None) -> bool:
    """Whether ``run_id`` exists; if it does, every stored file its resume will read is
    read (a corrupt one raises ``CorruptFileError`` naming it) and its MLflow run must be
    in the tracking store. Reads only: nothing is changed."""
    if not run_id:
        return False
    store = open_store(data_dir, endpoint_url=s3_endpoint_url)
    state = RunStore(store, run_id).read_state()
    if state is None:
        return False
    checked = (str(store.url), run_id, tracking_uri or state["tracking_uri"], json.dumps(state, sort_keys=True))
    if checked in _CHECKED:  # the CLI checked it just before starting the flow, which checks again
        return True
    ctx = RunContext(config=RunConfig.from_dict(state["config"]), data_dir=_ctx_data_dir(store, data_dir), run_id=run_id,
                     tracking_uri=tracking_uri or state["tracking_uri"], mlflow_run_id=state["mlflow_run_id"],
                     s3_endpoint_url=s3_endpoint_url)
    check_run_files(ctx, int(state.get("completed_rounds", -1)))
    from mlflow.exceptions import MlflowException

    try:
        ctx.mlflow.get_run(ctx.mlflow_run_id)
    except MlflowException:
        raise ValueError(f"the MLflow run {ctx.mlflow_run_id} of run {run_id!r} is not in the tracking store "
                         f"{ctx.tracking_uri}; resume with --tracking-uri {state['tracking_uri']} "
                         "(the store run.json names)") from None
    _CHECKED.add(checked)
    return True


_CHECKED: set[tuple] = set()  # (store, run id, tracking URI, run.json) checked by this process


def _ctx_data_dir(store, data_dir: str) -> str:
    return data_dir if str(data_dir).startswith("s3://") else str(store.url)


def open_run(config: RunConfig, data_dir: str, tracking_uri: str | None, run_id: str | None,
             s3_endpoint_url: str | None = None, overridden: tuple[str, ...] = ()) -> tuple[RunContext, int]:
    """A new run, or the existing run ``run_id`` resumed (with its stored config and
    tracking store; only the step budget may grow, and an ``overridden`` field that
    differs from the stored run is refused). A resume changes nothing until its files
    have been read (``check_resumable``). Returns (context, first round to do).

    run.json describes the run on its own: run id, env, method, when it was created, the
    data dir, the code version that last opened it and the env's facts (state names and
    units, actions, directions); an older run.json gains them here."""
    from envs import env_spec
    from infra.provenance import code_version

    store = open_store(data_dir, endpoint_url=s3_endpoint_url)
    run_id = run_id or f"{config.env}-{config.method}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"
    run = RunStore(store, run_id)
    state = run.read_state()
    if state is not None:
        config = resumed_config(RunConfig.from_dict(state["config"]), config, run_id, overridden)
        tracking_uri = tracking_uri or state["tracking_uri"]
        check_resumable(data_dir, run_id, tracking_uri, s3_endpoint_url)
        client = client_for(tracking_uri)
        mlflow_run_id = state["mlflow_run_id"]
        client.update_run(mlflow_run_id, status="RUNNING")
        _tag_resumed_code(client, mlflow_run_id)
    else:
        tracking_uri = tracking_uri or default_tracking_uri(data_dir)
        client = client_for(tracking_uri)
        experiment_id = ensure_experiment(client, f"gear-{config.env}", default_artifact_root(tracking_uri))
        params = config.to_params() | effective_params(config) | {"run_id": run_id, "data_dir": str(store.url)}
        mlflow_run_id = start_run(client, experiment_id, run_id, params,
                                  tags={"gear.run_id": run_id, "gear.env": config.env, "gear.method": config.method}
                                  | provenance_tags())
        log_bytes(client, mlflow_run_id, packages_text().encode(), "environment", "packages.txt")
        crash_point("run.after_create")
    created_at = (state or {}).get("created_at")
    if not created_at:  # a new run: now; an older run.json without it: when its MLflow run started
        started_s = client.get_run(mlflow_run_id).info.start_time / 1000 if state else time.time()
        created_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started_s))
    new_state = dict(state or {}) | {"config": config.to_dict(), "mlflow_run_id": mlflow_run_id,
                                     "tracking_uri": tracking_uri,
                                     "completed_rounds": (state or {}).get("completed_rounds", -1),
                                     "run_id": run_id, "env": config.env, "method": config.method,
                                     "created_at": created_at, "data_dir": str(store.url),
                                     "code_version": code_version(), "env_spec": env_spec(config.env).facts()}
    if new_state != state:
        run.write_state(new_state)
    crash_point("run.after_state")
    ctx = RunContext(config=config, data_dir=_ctx_data_dir(store, data_dir), run_id=run_id, tracking_uri=tracking_uri,
                     mlflow_run_id=mlflow_run_id, s3_endpoint_url=s3_endpoint_url)
    return ctx, new_state["completed_rounds"] + 1


def effective_params(config: RunConfig) -> dict[str, str]:
    """The values the run uses where its config says "the env's" (``density.bins=()``,
    ``exploration.episode_length=0``), and the env's facts the learner reads, as MLflow
    params (``effective.*``, ``env.*``)."""
    from envs import env_spec

    spec = env_spec(config.env)
    return {
        "effective.density.bins": str(tuple(config.density.bins or spec.density_bins)),
        "effective.exploration.episode_length": str(config.exploration.episode_length or spec.episode_length),
        "effective.labels_per_round": (f"schedule {config.label_schedule}" if config.label_schedule.strip()
                                       else str(config.labels_each_round(spec.labels_per_round))),
        "effective.max_labels": str(config.label_cap(spec.label_budget)),
        "effective.label_queries": config.queries(spec.label_queries),
        "effective.policy.state_jitter": str(config.policy_state_jitter(spec.state_jitter)),
        "effective.policy.ema_decay": str(config.policy_ema_decay(spec.ema_decay)),
        "effective.policy.blocked_weight": str(config.policy_blocked_weight(spec.blocked_weight)),
        "effective.exploration.goal_when_reachable": str(config.exploration_for(spec.goal_when_reachable)
                                                         .goal_when_reachable),
        "effective.oracle": config.oracle or (spec.oracles[0] if spec.oracles else "the env's"),
        "env.state_dim": str(spec.state_dim), "env.n_actions": str(spec.n_actions),
        "env.eval_horizon": str(spec.eval_horizon), "env.success_threshold": str(spec.success_threshold),
        "env.stop_threshold": str(spec.stop_threshold), "env.forward_goal": str(spec.forward_goal),
        "env.backward_goal": str(spec.backward_goal), "env.state_low": str(spec.state_low),
        "env.state_high": str(spec.state_high),
    }


def _tag_resumed_code(client, mlflow_run_id: str) -> None:
    """A resume by other code than the run's start is tagged (``gear.resumed_git_commit``,
    ``gear.resumed_package.*``); what the run started with stays as it was."""
    tags = client.get_run(mlflow_run_id).data.tags
    now = provenance_tags()
    for key, value in now.items():
        if key in tags and tags[key] != value:
            name = "gear.resumed_git_commit" if key == "mlflow.source.git.commit" else key.replace("gear.", "gear.resumed_", 1)
            client.set_tag(mlflow_run_id, name, value)


def load_run_context(data_dir: str, run_id: str, s3_endpoint_url: str | None = None) -> RunContext:
    """The context of an existing run, from its run.json."""
    store = open_store(data_dir, endpoint_url=s3_endpoint_url)
    state = RunStore(store, run_id).read_state()
    if state is None:
        raise ValueError(f"no run {run_id!r} under {store.url}; start it with `gear run --run-id {run_id}`")
    return RunContext(config=RunConfig.from_dict(state["config"]), data_dir=data_dir, run_id=run_id,
                      tracking_uri=state["tracking_uri"], mlflow_run_id=state["mlflow_run_id"],
                      s3_endpoint_url=s3_endpoint_url)


def acting_round(config: RunConfig, round_index: int) -> int:
    """The round whose checkpoints collect(round_index) acts with: the previous one, or
    with ``collect_ahead`` (collection overlapping the previous round's training) the
    one before it. -1: none (the warm start)."""
    if round_index == 0:
        return -1
    return round_index - 2 if config.collect_ahead and round_index >= 2 else round_index - 1


def submit_collection(ctx: RunContext, r: int, wait_for=None) -> list:
    """One ``collect`` task per collector for round ``r``, side by side."""
    return [collect.submit(ctx, r, k, acting_round(ctx.config, r), wait_for=wait_for)
            for k in range(ctx.config.collectors)]


def run_round(ctx: RunContext, r: int, collected: list | None = None) -> tuple[dict[str, float], list | None]:
    """One round of the DAG; returns the round's metrics and, with ``collect_ahead``,
    the next round's collection (already running while this round trains)."""
    c = ctx.config
    report_phase(ctx.run_id, r, "collecting")
    collected = collected if collected is not None else submit_collection(ctx, r)
    ahead = None
    if c.collect_ahead and 1 <= r < c.n_rounds:
        ahead = submit_collection(ctx, r + 1, wait_for=collected)
    futures = {}
    if c.uses_density:
        futures["density"] = train_density.submit(ctx, r, wait_for=collected)
    if c.uses_labels:
        requested = label_request.submit(ctx, r, wait_for=collected)
        harvested = harvest_labels.submit(ctx, r, wait_for=[requested])
        futures["proximity"] = train_proximity.submit(ctx, r, wait_for=[harvested])
        futures["request"] = requested
        futures["harvest"] = harvested
    if c.reward == "classifier":
        futures["classifier"] = train_classifier.submit(ctx, r, wait_for=collected)
    # an RL learner's update scores the round's rollouts with this round's reward model
    reward_model = {"proximity": "proximity", "classifier": "classifier"}.get(c.reward)
    futures["policy"] = train_policy.submit(ctx, r, wait_for=collected + ([futures[reward_model]] if reward_model else []))
    metrics: dict[str, float] = collection_metrics([f.result() for f in collected])
    report_phase(ctx.run_id, r, "training")
    outs = {name: fut.result() for name, fut in futures.items()}
    for name, out in outs.items():
        if name == "harvest":
            metrics["labels_new_harvested"] = float(out["new_labels"])
            metrics.update(harvest_metrics(out["accepted_assignments"], out["rejected_assignments"],
                                           out["spent_usd"], c.labeler))
        elif name != "request":
            metrics.update(out["metrics"])
    if c.uses_labels:  # crowd trouble never stops the round: it is counted (label_request, harvest_labels)
        metrics.update(label_trouble_metrics(outs["request"], outs["harvest"]))
    env_steps = steps_through_round(ctx, r)
    if r == 0 or r % c.eval_every_rounds == 0 or r == c.n_rounds:
        report_phase(ctx.run_id, r, "evaluating")
        evaluated = evaluate.submit(ctx, r, env_steps, wait_for=[futures["policy"]]).result()["metrics"]
        metrics.update(evaluated)
        published = publish_policy.submit(ctx, r, env_steps, evaluated).result()
        metrics["time_publish_s"] = float(published.get("time_publish_s", 0.0))
    if c.uses_labels:
        metrics.update(label_metrics(ctx))
    if c.labeler == "mturk" and "eval_success_rate" in metrics:
        log_bytes(ctx.mlflow, ctx.mlflow_run_id, json.dumps(mturk_hit_ids(ctx), indent=1).encode(), "mturk", "hit_ids.json")
        from infra.crowd_report import report_to_mlflow  # labels/report.md + labels/workers.csv

        report_to_mlflow(ctx.store, ctx.mlflow, ctx.mlflow_run_id, (metrics["eval_success_rate"], env_steps))
    metrics["env_steps"] = float(env_steps)
    metrics["round"] = float(r)
    return metrics, ahead


@flow(name="gear-run")
def gear_run_flow(env: str = "four_rooms", method: str = "gear", labeler: str = "oracle", steps: int = 30_000,
                  seed: int = 0, data_dir: str = "./gear-data", tracking_uri: str | None = None,
                  run_id: str | None = None, overrides: dict | None = None,
                  s3_endpoint_url: str | None = None, collectors: int | None = None) -> dict:
    """Train one goal-conditioned policy reset-free, with labels from ``labeler`` and
    ``collectors`` robots collecting side by side (default 1, or the resumed run's).
    The tasks run on the flow's task runner (threads by default; the CLI's
    ``--task-runner dask`` gives them a Dask cluster)."""
    logger = get_run_logger()
    overrides = dict(overrides or {})
    if collectors is not None:
        overrides["collectors"] = collectors
    config = build_config(env, method, labeler, steps, seed, overrides)
    check_label_settings(config.labeler)  # e.g. GEAR_MTURK_REWARD / _BUDGET_USD refused before any work
    ctx, first = open_run(config, data_dir, tracking_uri, run_id, s3_endpoint_url, tuple(overrides))
    config = ctx.config
    logger.info("run %s (MLflow run %s): rounds %d..%d, %d collector(s)", ctx.run_id, ctx.mlflow_run_id, first,
                config.n_rounds, config.collectors)
    client = ctx.mlflow
    last: dict[str, float] = {}
    started = time.time()
    collected = None
    try:
        for r in range(first, config.n_rounds + 1):
            record = finish_round(ctx, r, started, collected)
            collected = record.pop("ahead", None)
            last.update(record["metrics"])
            report_progress(ctx.run_id, r, config.n_rounds, last)
        summary = final_summary(ctx)
        crash_point("run.before_finish")
        client.set_terminated(ctx.mlflow_run_id, status="FINISHED")
    except BaseException as exc:
        with contextlib.suppress(Exception):  # a run stopped by an error is FAILED, by Ctrl-C KILLED
            client.set_terminated(ctx.mlflow_run_id, status="FAILED" if isinstance(exc, Exception) else "KILLED")
        raise
    logger.info("finished: %s", summary)
    return summary


def finish_round(ctx: RunContext, r: int, started: float, collected: list | None) -> dict:
    """Round ``r`` run (unless its record shows it ran before a crash), its metrics
    logged exactly once and the run state advanced. Returns the round's record (with,
    under ``ahead``, the next round's collection when ``collect_ahead`` started it)."""
    store, client = ctx.store, ctx.mlflow
    name = record_name("round", r)
    record = store.read_record(name)
    state = store.read_state() or {}
    if record is None:
        round_started = time.perf_counter()
        metrics, ahead = run_round(ctx, r, collected)
        metrics["wall_seconds"] = time.time() - started
        metrics["time_round_s"] = time.perf_counter() - round_started
        if state.get("last_tracking_s") is not None:
            metrics["time_tracking_prev_s"] = state["last_tracking_s"]  # the previous round's MLflow logging
        record = {"step": int(metrics["env_steps"]), "timestamp_ms": int(time.time() * 1000),
                  "metrics": {k: float(v) for k, v in metrics.items()}}
        store.write_record(name, record)
        crash_point("round.after_record")
        logged = False
    else:  # the round finished before a crash: its metrics may have reached MLflow too
        ahead = None
        logged = logged_at_step(client, ctx.mlflow_run_id, "round", record["step"])
    tracked = time.perf_counter()
    if not logged:
        log_metrics(client, ctx.mlflow_run_id, record["metrics"], step=record["step"], timestamp_ms=record["timestamp_ms"])
    if "eval_success_rate" in record["metrics"]:  # drawn again whole, so a resume may draw it twice
        log_success_curve(client, ctx.mlflow_run_id, f"{ctx.config.env} / {ctx.config.method} / seed {ctx.config.seed}",
                          episodes=ctx.config.eval_episodes if ctx.config.eval_batch >= ctx.config.eval_episodes else None)
    crash_point("round.after_metrics")
    state["completed_rounds"] = r
    state["last_tracking_s"] = time.perf_counter() - tracked
    store.write_state(state)
    crash_point("round.after_state")
    return record | {"ahead": ahead}


def final_summary(ctx: RunContext) -> dict:
    client = ctx.mlflow
    hist = client.get_metric_history(ctx.mlflow_run_id, "eval_success_rate")
    labels = ctx.store.read_labels()
    final = max(hist, key=lambda m: m.step) if hist else None

    def at_final(key: str) -> float:
        values = [m.value for m in client.get_metric_history(ctx.mlflow_run_id, key) if final and m.step == final.step]
        return values[-1] if values else float("nan")

    episodes = at_final("eval_episodes")  # logged since evaluations run to a precision

    return {
        "run_id": ctx.run_id,
        "mlflow_run_id": ctx.mlflow_run_id,
        "tracking_uri": ctx.tracking_uri,
        "final_success_rate": final.value if final else float("nan"),
        "final_success_low": at_final("eval_success_low"),
        "final_success_high": at_final("eval_success_high"),
        "eval_episodes": ctx.config.eval_episodes if math.isnan(episodes) else int(episodes),
        "final_greedy_success_rate": at_final("eval_greedy_success_rate"),
        "final_memory_success_rate": at_final("eval_memory_success_rate"),
        "env_steps": final.step if final else 0,
        "labels_used": int(len(labels)),
        "ui_command": ui_command(ctx.tracking_uri),
    }
