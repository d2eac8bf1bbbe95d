"""``gear sweep``: one run per (env, method, seed), side by side, then the results.

    gear sweep --envs four_rooms locobot --methods gear huge gcsl --seeds 0 1 2 --steps 20000
    gear sweep ... --task-runner dask --dask-workers 2      # runs at once: Dask workers
    gear sweep ... --max-parallel 2                          # runs at once: threads

Wire it into a parser with ``add_sweep_parser(subparsers)``; ``cmd_sweep(args)`` runs it.
"""

from __future__ import annotations

import argparse
import os

DEFAULT_METHODS = ("gear", "huge", "gcsl")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed {text!r} is not an integer; give integers >= 0") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed {value} is not accepted: seeds are integers >= 0")
    return value


def parse_steps_per_env(items: list[str]) -> dict[str, int]:
    """``["locobot=40000", ...]`` as ``{"locobot": 40000}``; raises ValueError naming a
    bad item."""
    out: dict[str, int] = {}
    for item in items:
        env, sep, raw = item.partition("=")
        env = env.strip()
        try:
            steps = int(raw)
        except ValueError:
            steps = 0
        if not sep or not env or steps <= 0:
            raise ValueError(f"--steps-per-env {item!r} is not ENV=N with N a positive number of env steps")
        if env in out:
            raise ValueError(f"--steps-per-env names {env!r} twice; give each env once")
        out[env] = steps
    return out


def parse_overrides_per_env(items: list[str]) -> dict[str, dict]:
    """``["pusher:demos=10", ...]`` as ``{"pusher": {"demos": 10}}`` (values as ``--set``'s);
    raises ValueError naming a bad item."""
    from flows.cli import _parse_overrides

    out: dict[str, dict] = {}
    for item in items:
        env, sep, setting = item.partition(":")
        if not sep or not env.strip() or "=" not in setting:
            raise ValueError(f"--set-env {item!r} is not ENV:KEY=VALUE (e.g. pusher:demos=10)")
        out.setdefault(env.strip(), {}).update(_parse_overrides([setting]))
    return out


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    """Adds the ``sweep`` sub-command to ``subparsers`` (an argparse sub-parser set)."""
    from flows.cli import _count, _positive_int, add_task_runner_arguments
    from gear_core.parts import METHODS

    parser = subparsers.add_parser("sweep", help="train one run per (env, method, seed) side by side; "
                                                 "a results table and a success-curve figure")
    parser.add_argument("--envs", nargs="+", default=["four_rooms"], help="environments (see `gear envs`)")
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), help="methods: " + ", ".join(METHODS))
    parser.add_argument("--seeds", nargs="+", type=_seed, default=[0, 1, 2])
    parser.add_argument("--steps", type=_positive_int, default=20_000, help="env-step budget of each run")
    parser.add_argument("--steps-per-env", action="append", default=[], metavar="ENV=N",
                        help="another budget for one env's runs, e.g. --steps-per-env locobot=40000 (repeatable)")
    parser.add_argument("--data-dir", default="./gear-data", help="folder or s3://bucket/prefix for the runs and the report")
    parser.add_argument("--tracking-uri", default=None,
                        help="MLflow tracking URI (default: a local tracking server over the data dir's mlflow.db)")
    parser.add_argument("--name", default="sweep",
                        help="the sweep's name: its run ids (sweep-NAME-ENV-METHOD-sSEED) and report folder")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field of every run, e.g. --set policy.updates_per_round=100 (JSON values)")
    parser.add_argument("--set-env", action="append", default=[], metavar="ENV:KEY=VALUE",
                        help="override a config field of one env's runs, over --set, e.g. --set-env pusher:demos=10 "
                             "(repeatable)")
    parser.add_argument("--max-parallel", type=_count("--max-parallel", "runs trained at once"), default=None,
                        help="runs trained at once on threads (--task-runner threads; default: one per core)")
    add_task_runner_arguments(parser)
    return parser


def make_sweep_task_runner(task_runner: str, dask_address: str | None, dask_workers: int | None,
                           max_parallel: int | None):
    """The sweep's task runner: Dask (the workers bound how many runs train at once) or
    threads, ``max_parallel`` at once (default one per core)."""
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.sweep import DEFAULT_PARALLEL
    from flows.task_runners import make_task_runner

    if max_parallel is not None and task_runner != "threads":
        raise ValueError(f"--max-parallel {max_parallel} sets the threads runner; with --task-runner {task_runner} "
                         "the number of workers (--dask-workers) is how many runs train at once")
    runner = make_task_runner(task_runner, dask_address, dask_workers)  # an unreachable cluster fails here
    if task_runner == "threads":
        runner = ThreadPoolTaskRunner(max_workers=max_parallel or DEFAULT_PARALLEL)
    return runner


def cmd_sweep(args) -> int:
    """Checks every value (ValueError naming the bad one) before any work, starts a local
    MLflow tracking server over the data dir's store unless ``--tracking-uri`` is given,
    runs the ``gear-sweep`` flow, and prints the table per (env, method) and the paths.

    Prefect's temporary API server is spawned first (``flows.run_progress.EarlyServer``,
    as for ``gear run``), and ``PREFECT_API_URL`` points at it before the Dask workers
    start, so they report to it: without it each worker process started a temporary
    server of its own, over the same database, each costing a start-up (about a minute
    on this 2-core machine while the runs train)."""
    from flows.run_progress import start_prefect_server_early

    server = start_prefect_server_early()  # beside the imports and checks below
    from flows.cli import _parse_overrides
    from flows.sweep import plan_sweep, prepare_sweep, sweep_flow, sweep_tracking
    from infra.sweep_report import aggregate_table_markdown
    from infra.tracking import default_tracking_uri, ui_command

    os.environ.setdefault("GEAR_TORCH_THREADS", "1")  # before the runner starts its workers: runs share the cores
    overrides = _parse_overrides(args.set)
    steps_per_env = parse_steps_per_env(args.steps_per_env)
    per_env = parse_overrides_per_env(args.set_env)
    values = (args.envs, args.methods, args.seeds, args.steps, args.data_dir, args.name, overrides, steps_per_env,
              per_env)
    plan_sweep(*values)  # the values, before anything is created
    runner = make_sweep_task_runner(args.task_runner, args.dask_address, args.dask_workers, args.max_parallel)
    _, specs = prepare_sweep(*values)  # the data dir and the runs stored in it
    server.wait()
    with sweep_tracking(specs[0].data_dir, args.tracking_uri) as uri:
        summary = sweep_flow.with_options(task_runner=runner)(
            envs=args.envs, methods=args.methods, seeds=args.seeds, steps=args.steps, data_dir=args.data_dir,
            tracking_uri=uri, name=args.name, overrides=overrides, steps_per_env=steps_per_env or None,
            overrides_per_env=per_env or None)
    print(aggregate_table_markdown(summary["rows"]))
    print(f"runs:              {summary['ran']} trained, {summary['already_finished']} already finished")
    for kind, path in summary["paths"].items():
        print(f"{kind + ':':19s}{path}")
    print(f"MLflow sweep run:  {summary['parent_mlflow_run_id']} (experiment gear-sweeps)")
    browse = args.tracking_uri or ui_command(default_tracking_uri(specs[0].data_dir))
    print(f"browse the runs:   {browse}")
    return 0
