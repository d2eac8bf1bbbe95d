"""A sweep: one training run per (env, method, seed), side by side, then a results table
and a success-curve figure.

    sweep_flow (gear-sweep)
      ├─ sweep_run(four_rooms, gear, s0) ── gear-run (child flow) ─┐
      ├─ sweep_run(four_rooms, gear, s1) ── gear-run (child flow) ─┤
      └─ ...                                                       └─> results.md/.csv/.json,
                                                                        success_curves.png,
                                                                        parent MLflow run

Each ``sweep_run`` task runs one ``gear_run_flow`` as a child flow in the process it
lands in (a Dask worker, or a thread of the flow's process), so the task runner sets
how many runs train at once: with Dask the number of workers, with threads its
``max_workers``. Runs have deterministic ids (``sweep-<name>-<env>-<method>-s<seed>``),
so invoking the same sweep again resumes the runs that did not finish and only reads
back the ones that did (in the flow's own process: a sweep whose runs are all finished
starts no Dask worker). Labels come from the oracle.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository
from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from prefect.task_runners import ThreadPoolTaskRunner

from gear_core.config import RunConfig
from infra.blob_store import BlobStore, open_store
from infra.shards import RunStore
from infra.sweep_report import aggregate_rows, results_csv, results_json, results_table_markdown, success_curve_figure
from infra.tracking import client_for, default_artifact_root, default_tracking_uri, ensure_experiment, log_metrics
from infra.tracking_server import local_tracking_server

SWEEP_EXPERIMENT = "gear-sweeps"
SWEEP_TAG = "gear.sweep"
SWEEP_LABELER = "oracle"
DEFAULT_PARALLEL = max(1, os.cpu_count() or 1)
REPORT_FILES = {"markdown": "results.md", "csv": "results.csv", "json": "results.json", "figure": "success_curves.png"}
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]+$")
_RUN_ID_MAX = 128  # infra.shards.RunStore's limit


@dataclass(frozen=True)
class SweepRunSpec:
    """One run of a sweep, small and picklable (it travels to a Dask worker)."""

    sweep: str
    env: str
    method: str
    seed: int
    steps: int
    data_dir: str
    tracking_uri: str | None
    overrides: dict
    run_id: str


def sweep_run_id(name: str, env: str, method: str, seed: int) -> str:
    return f"sweep-{name}-{env}-{method}-s{seed}"


def run_is_finished(state: dict | None, steps: int) -> bool:
    """A run's run.json says it trained ``steps`` env steps through its last round."""
    if not state:
        return False
    config = RunConfig.from_dict(state["config"])
    return config.steps == steps and state.get("completed_rounds") == config.n_rounds


@contextlib.contextmanager
def sweep_tracking(data_dir: str, tracking_uri: str | None) -> Iterator[str]:
    """``tracking_uri`` when given; otherwise a local MLflow tracking server over the
    data dir's own store (``mlflow.db`` and ``mlartifacts/`` in it), the single writer
    while several runs log at once, for as long as the block lasts."""
    if tracking_uri:
        yield tracking_uri
        return
    backend = default_tracking_uri(data_dir)
    artifacts = default_artifact_root(backend)
    with local_tracking_server(backend, artifacts) as uri:
        yield uri


def _unique(kind: str, values: list) -> list:
    if not isinstance(values, (list, tuple)) or not values:
        raise ValueError(f"{kind}: give at least one, got {values!r}")
    seen = [v for i, v in enumerate(values) if v in values[:i]]
    if seen:
        raise ValueError(f"{kind} {list(values)}: {seen[0]!r} is given twice; give each once")
    return list(values)


def _positive_steps(what: str, value) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{what} {value!r} is not accepted: the step budget must be a positive integer")
    return value


def plan_sweep(envs: list[str], methods: list[str], seeds: list[int], steps: int, data_dir: str, name: str,
               overrides: dict | None, steps_per_env: dict[str, int] | None,
               overrides_per_env: dict[str, dict] | None = None) -> list[SweepRunSpec]:
    """The sweep's runs, every (env, method) checked with ``build_config`` first; raises
    ValueError naming the first bad value. ``overrides_per_env`` adds (or replaces) an
    env's own overrides over ``overrides`` (e.g. the pusher's teleoperated demos).
    Touches nothing (``prepare_sweep`` resolves the data dir, the flow fills in the
    tracking URI)."""
    from flows.gear_flow import build_config

    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"sweep name {name!r} is not accepted: use letters, digits, '.', '_' or '-'")
    envs, methods, seeds = _unique("envs", envs), _unique("methods", methods), _unique("seeds", seeds)
    for seed in seeds:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed {seed!r} is not accepted: seeds are integers >= 0")
    _positive_steps("steps", steps)
    steps_per_env = dict(steps_per_env or {})
    for env, env_steps in steps_per_env.items():
        if env not in envs:
            raise ValueError(f"steps per env names {env!r}, which is not one of the sweep's envs ({', '.join(envs)})")
        _positive_steps(f"steps for env {env!r}:", env_steps)
    if overrides is not None and not isinstance(overrides, dict):
        raise ValueError(f"overrides must be a dict of config fields, got {overrides!r}")
    overrides_per_env = dict(overrides_per_env or {})
    for env, extra in overrides_per_env.items():
        if env not in envs:
            raise ValueError(f"overrides per env name {env!r}, which is not one of the sweep's envs ({', '.join(envs)})")
        if not isinstance(extra, dict):
            raise ValueError(f"the overrides of env {env!r} must be a dict of config fields, got {extra!r}")
    specs = []
    for env in envs:
        env_overrides = {**(overrides or {}), **overrides_per_env.get(env, {})}
        for method in methods:
            build_config(env, method, SWEEP_LABELER, steps_per_env.get(env, steps), seeds[0], env_overrides)
            for seed in seeds:
                run_id = sweep_run_id(name, env, method, seed)
                if len(run_id) > _RUN_ID_MAX:
                    raise ValueError(f"sweep name {name!r} is too long: run id {run_id!r} has more than "
                                     f"{_RUN_ID_MAX} characters")
                specs.append(SweepRunSpec(sweep=name, env=env, method=method, seed=seed,
                                          steps=steps_per_env.get(env, steps), data_dir=data_dir, tracking_uri=None,
                                          overrides=env_overrides, run_id=run_id))
    return specs


def check_stored_runs(specs: list[SweepRunSpec]) -> None:
    """Refuses, before any run starts, a sweep whose stored runs it could not resume: a
    run stored with another value of an overridden config field, or with a larger step
    budget than the sweep gives it."""
    from flows.gear_flow import build_config

    for spec in specs:
        state = RunStore(open_store(spec.data_dir), spec.run_id).read_state()
        if state is None:
            continue
        stored = RunConfig.from_dict(state["config"])
        if stored.steps > spec.steps:
            raise ValueError(f"run {spec.run_id!r} is stored with steps={stored.steps}, more than the sweep's "
                             f"{spec.steps}; give at least {stored.steps} steps or another sweep name")
        given = build_config(spec.env, spec.method, SWEEP_LABELER, spec.steps, spec.seed, spec.overrides).to_params()
        kept = stored.to_params()
        changed = sorted(k for k in kept if k != "steps" and given.get(k) != kept[k]
                         and any(k == o or k.startswith(o + ".") for o in spec.overrides))
        if changed:
            raise ValueError(f"run {spec.run_id!r} is stored with " + ", ".join(f"{k}={kept[k]}" for k in changed)
                             + ", not " + ", ".join(str(given.get(k)) for k in changed)
                             + "; a sweep keeps its runs' config: drop these overrides or give another sweep name")


def prepare_sweep(envs: list[str], methods: list[str], seeds: list[int], steps: int, data_dir: str, name: str,
                  overrides: dict | None, steps_per_env: dict[str, int] | None,
                  overrides_per_env: dict[str, dict] | None = None) -> tuple[BlobStore, list[SweepRunSpec]]:
    """Every check before a sweep's work (``plan_sweep``, then the data dir, then
    ``check_stored_runs``); returns the data dir's store and the runs, their data dir
    made absolute (a folder resolved on this machine) for whichever worker takes them."""
    specs = plan_sweep(envs, methods, seeds, steps, data_dir, name, overrides, steps_per_env, overrides_per_env)
    store = open_store(data_dir)
    location = data_dir if str(data_dir).startswith("s3://") else store.url
    specs = [replace(s, data_dir=location) for s in specs]
    check_stored_runs(specs)
    return store, specs


def _history(client, mlflow_run_id: str, key: str) -> list[tuple[int, float]]:
    """(step, value) of a metric, one per step (the latest logged), by step."""
    by_step: dict[int, tuple[int, float]] = {}
    for m in client.get_metric_history(mlflow_run_id, key):
        if m.step not in by_step or m.timestamp >= by_step[m.step][0]:
            by_step[m.step] = (m.timestamp, m.value)
    return [(step, value) for step, (_, value) in sorted(by_step.items())]


def _at_step(history: list[tuple[int, float]], step: int | None) -> float:
    """The value at ``step`` (NaN where the run logged none: runs evaluated before intervals were logged)."""
    return next((v for s, v in history if s == step), float("nan"))


def _mean_of(history: list[tuple[int, float]]) -> float:
    values = [v for _, v in history if v == v]
    return float(sum(values) / len(values)) if values else float("nan")


def read_run_result(client, spec: SweepRunSpec, mlflow_run_id: str, ran: bool) -> dict:
    """The table row and the success curve of one run, read from MLflow. Wall time is
    the run's rounds, summed (``time_round_s``, over every invocation that trained it);
    ``subgoals_reached``: the share of commanded sub-goals the robot reached
    (``fraction_subgoals_reached``), averaged over the rounds.""" 
    curve = _history(client, mlflow_run_id, "eval_success_rate")
    greedy = _history(client, mlflow_run_id, "eval_greedy_success_rate")
    remembering = _history(client, mlflow_run_id, "eval_memory_success_rate")
    metrics = client.get_run(mlflow_run_id).data.metrics
    row = {"env": spec.env, "method": spec.method, "seed": spec.seed,
           "final_success": curve[-1][1] if curve else float("nan"),
           **{f"final_success_{end}": _at_step(_history(client, mlflow_run_id, f"eval_success_{end}"),
                                              curve[-1][0] if curve else None) for end in ("low", "high")},
           "best_success": max(v for _, v in curve) if curve else float("nan"),
           "final_greedy_success": greedy[-1][1] if greedy else float("nan"),
           "final_memory_success": remembering[-1][1] if remembering else float("nan"),
           "subgoals_reached": _mean_of(_history(client, mlflow_run_id, "fraction_subgoals_reached")),
           "labels": int(metrics.get("labels_total", 0)),
           "env_steps": int(metrics.get("env_steps", 0)),
           "wall_s": sum(v for _, v in _history(client, mlflow_run_id, "time_round_s")),
           "run_id": spec.run_id, "mlflow_run_id": mlflow_run_id, "ran": ran}
    return {"row": row, "curve": curve}


@task(name="sweep_run", cache_policy=NO_CACHE, retries=1, task_run_name="sweep_run-{spec.run_id}")
def sweep_run(spec: SweepRunSpec) -> dict:
    """Trains one run of the sweep (a ``gear-run`` child flow in this process) unless
    its run.json says it is finished, then returns its row and success curve from
    MLflow: ``{"row": {...}, "curve": [(env steps, success), ...]}``."""
    from flows.gear_flow import gear_run_flow

    logger = get_run_logger()
    store = RunStore(open_store(spec.data_dir), spec.run_id)
    ran = not run_is_finished(store.read_state(), spec.steps)
    if ran:
        gear_run_flow(env=spec.env, method=spec.method, labeler=SWEEP_LABELER, steps=spec.steps, seed=spec.seed,
                      data_dir=spec.data_dir, tracking_uri=spec.tracking_uri, run_id=spec.run_id,
                      overrides=dict(spec.overrides))
    else:
        logger.info("run %s is finished (%d env steps): reading its results", spec.run_id, spec.steps)
    mlflow_run_id = store.read_state()["mlflow_run_id"]
    client = client_for(spec.tracking_uri)
    client.set_tag(mlflow_run_id, SWEEP_TAG, spec.sweep)
    return read_run_result(client, spec, mlflow_run_id, ran)


def run_sweep_tasks(store: BlobStore, specs: list[SweepRunSpec],
                    on_progress: Callable[[dict[str, dict]], None] | None = None) -> list[dict]:
    """Each run's ``sweep_run`` result, in ``specs`` order. The runs to train are
    submitted to the flow's task runner; the runs already finished are read back by a
    ``sweep_run`` called in the flow's own process (no worker needed: a sweep whose runs
    are all finished starts no Dask cluster). While runs train, ``on_progress`` gets
    the results so far (run id -> result) each time one more has ended. Once all have
    ended, raises RuntimeError naming the runs that failed (the others are stored)."""
    finished = {s.run_id for s in specs if run_is_finished(RunStore(store, s.run_id).read_state(), s.steps)}
    futures = {s.run_id: sweep_run.submit(s) for s in specs if s.run_id not in finished}
    states = {s.run_id: sweep_run(s, return_state=True) for s in specs if s.run_id in finished}
    results = {run_id: state.result() for run_id, state in states.items() if state.is_completed()}
    run_id_of = {future: run_id for run_id, future in futures.items()}
    for future in as_completed(list(futures.values())):
        future.wait()  # ended: this only records its final state on the future
        run_id = run_id_of[future]
        states[run_id] = future.state
        if future.state.is_completed():
            results[run_id] = future.result()
        if len(states) < len(specs) and on_progress is not None:
            try:
                on_progress(dict(results))
            except Exception as exc:  # noqa: BLE001 - a report that cannot be written must not stop the runs
                get_run_logger().warning("sweep: the partial report was not written (%s: %s); the runs go on",
                                         type(exc).__name__, exc)
    failed = [(run_id, state) for run_id, state in states.items() if not state.is_completed()]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(specs)} sweep runs failed ("
                           + "; ".join(f"{run_id}: {state.message}" for run_id, state in failed)
                           + "); the others are stored: invoke the sweep again to resume the failed ones")
    return [results[s.run_id] for s in specs]


def curves_of(specs: list[SweepRunSpec], results: dict[str, dict]) -> dict:
    """``{env: {method: {seed: curve}}}`` of the runs in ``results`` (by run id)."""
    curves: dict = {}
    for spec in specs:
        if spec.run_id in results:
            curves.setdefault(spec.env, {}).setdefault(spec.method, {})[spec.seed] = results[spec.run_id]["curve"]
    return curves


def write_report_files(store, name: str, rows: list[dict], curves: dict, folder: Path,
                       pending: list[str] | None = None) -> dict[str, str]:
    """results.md, .csv, .json and success_curves.png written in ``folder`` and under
    ``sweeps/<name>/`` of the store (``pending``: the runs still training, named in
    results.md); returns where each went in the store."""
    (folder / REPORT_FILES["markdown"]).write_text(results_table_markdown(rows, pending or ()))
    (folder / REPORT_FILES["csv"]).write_text(results_csv(rows))
    (folder / REPORT_FILES["json"]).write_text(results_json(rows, curves))
    success_curve_figure(curves, folder / REPORT_FILES["figure"])
    paths = {}
    for kind, filename in REPORT_FILES.items():
        key = f"sweeps/{name}/{filename}"
        store.put_bytes(key, (folder / filename).read_bytes())
        paths[kind] = f"{store.url}/{key}"
    return paths


def write_partial_report(store, name: str, specs: list[SweepRunSpec], results: dict[str, dict]) -> None:
    """The report of the runs finished so far, under ``sweeps/<name>/`` of the store
    only (the parent MLflow run gets the whole one at the end); the runs not in
    ``results`` (training, waiting, or failed) are named as not finished."""
    rows = [results[s.run_id]["row"] for s in specs if s.run_id in results]
    with tempfile.TemporaryDirectory() as tmp:
        write_report_files(store, name, rows, curves_of(specs, results), Path(tmp),
                           pending=[s.run_id for s in specs if s.run_id not in results])


def parent_run(client, tracking_uri: str, name: str, tags: dict[str, str]) -> str:
    """The sweep's MLflow run in experiment ``gear-sweeps`` (found by its tag
    ``gear.sweep=<name>``, or created), marked running, with ``tags`` set."""
    experiment_id = ensure_experiment(client, SWEEP_EXPERIMENT, default_artifact_root(tracking_uri))
    found = client.search_runs([experiment_id], filter_string=f"tags.`{SWEEP_TAG}` = '{name}'", max_results=1)
    if found:
        run_id = found[0].info.run_id
        client.update_run(run_id, status="RUNNING")
    else:
        run_id = client.create_run(experiment_id, run_name=f"sweep-{name}", tags={SWEEP_TAG: name}).info.run_id
    for key, value in tags.items():
        client.set_tag(run_id, key, value)
    return run_id


def write_report(store, name: str, rows: list[dict], curves: dict, client, tracking_uri: str,
                 parent_run_id: str) -> dict[str, str]:
    """results.md, .csv, .json and success_curves.png under ``sweeps/<name>/`` of the
    store, and as artifacts of the parent run; returns where each went."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_report_files(store, name, rows, curves, Path(tmp))
        log_files(client, tracking_uri, parent_run_id, [Path(tmp) / f for f in REPORT_FILES.values()])
    return paths


def log_files(client, tracking_uri: str, mlflow_run_id: str, files: list[Path]) -> None:
    """Logs ``files`` to the run's artifact root through a repository opened for
    ``tracking_uri``. (``MlflowClient.log_artifact`` reuses the repository this process
    first opened for the run, by run id alone: a sweep invoked again in the same
    process, through a new server's port, would write to the old, stopped one.)"""
    repo = get_artifact_repository(client.get_run(mlflow_run_id).info.artifact_uri, tracking_uri=tracking_uri)
    for path in files:
        repo.log_artifact(str(path))


@flow(name="gear-sweep", task_runner=ThreadPoolTaskRunner(max_workers=DEFAULT_PARALLEL))
def sweep_flow(envs: list[str], methods: list[str], seeds: list[int], steps: int, data_dir: str = "./gear-data",
               tracking_uri: str | None = None, name: str = "sweep", overrides: dict | None = None,
               steps_per_env: dict[str, int] | None = None, overrides_per_env: dict[str, dict] | None = None) -> dict:
    """One run per (env, method, seed) with oracle labels, ``steps`` env steps each
    (``steps_per_env`` sets an env's own), ``overrides`` applied to every config and
    ``overrides_per_env`` to one env's over them; then
    the report under ``<data_dir>/sweeps/<name>/`` (results.md, results.csv,
    results.json, success_curves.png), also logged to the sweep's parent MLflow run
    (experiment ``gear-sweeps``, tag ``gear.sweep=<name>``, reused by a later
    invocation; the runs are tagged ``gear.sweep`` too).

    Every value is checked before any work (a bad env, method, seed, step budget, name
    or override raises ValueError naming it), and so are the runs a previous invocation
    stored. Runs already finished are not trained again (and are read back in the
    flow's process, see ``run_sweep_tasks``); the others start or resume, as many at
    once as the task runner takes: Dask's workers, or the threads' ``max_workers``
    (default one per core).

    ``tracking_uri`` None: a local MLflow tracking server over ``<data_dir>/mlflow.db``
    (artifacts in ``<data_dir>/mlartifacts``) runs for the flow's duration, the single
    writer of the SQLite file while runs log at once (the CLI starts it itself and
    passes its URI). A run records the URI it was trained with in its run.json; a
    finished run's results are read back through the URI the current sweep uses, which
    must reach the same store (a server on another port over the same DB does).

    Returns ``{"name", "rows", "curves", "paths", "parent_mlflow_run_id",
    "tracking_uri", "ran", "already_finished", "wall_s"}``: ``ran`` runs trained (or
    resumed) by this invocation, ``already_finished`` found finished."""
    started = time.perf_counter()
    logger = get_run_logger()
    store, specs = prepare_sweep(envs, methods, seeds, steps, data_dir, name, overrides, steps_per_env,
                                 overrides_per_env)
    with sweep_tracking(specs[0].data_dir, tracking_uri) as uri:
        logger.info("sweep %s: %d runs, tracking %s", name, len(specs), uri)
        client = client_for(uri)
        for env in dict.fromkeys(s.env for s in specs):  # the runs' experiments, before runs racing to create one
            ensure_experiment(client, f"gear-{env}", default_artifact_root(uri))
        results = run_sweep_tasks(store, [replace(s, tracking_uri=uri) for s in specs],
                                  on_progress=lambda so_far: write_partial_report(store, name, specs, so_far))
        rows = [r["row"] for r in results]
        curves = curves_of(specs, {s.run_id: r for s, r in zip(specs, results)})
        parent = parent_run(client, uri, name, {"gear.sweep.envs": ",".join(envs), "gear.sweep.methods": ",".join(methods),
                                           "gear.sweep.seeds": ",".join(map(str, seeds)), "gear.sweep.steps": str(steps),
                                           "gear.sweep.steps_per_env": str(steps_per_env or {}),
                                           "gear.sweep.overrides": str(overrides or {}),
                                           "gear.sweep.overrides_per_env": str(overrides_per_env or {})})
        paths = write_report(store, name, rows, curves, client, uri, parent)
        ran = sum(1 for r in rows if r["ran"])
        summary_metrics = {"runs_ran": ran, "runs_already_finished": len(rows) - ran}
        for a in aggregate_rows(rows):
            summary_metrics[f"mean_final_success/{a['env']}/{a['method']}"] = a["mean_final_success"]
        log_metrics(client, parent, summary_metrics, step=0)
        client.set_terminated(parent, status="FINISHED")
    return {"name": name, "rows": rows, "curves": curves, "paths": paths, "parent_mlflow_run_id": parent,
            "tracking_uri": uri, "ran": ran, "already_finished": len(rows) - ran,
            "wall_s": time.perf_counter() - started}
