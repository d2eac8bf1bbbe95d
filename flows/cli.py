"""The ``gear`` command line.

    gear run --env four_rooms --method gear --labeler oracle --steps 30000 --seed 0 --data-dir ./gear-data
    gear run --run-id RUN_ID ...           # resume a run that was stopped
    gear sweep --envs four_rooms locobot --methods gear gcsl --seeds 0 1 --steps 20000
    gear label serve --run-id RUN_ID       # the local labelling page
    gear labels report --run-id RUN_ID     # annotators and costs of a run's MTurk labels
    gear envs                               # list the environments
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer; give a positive number of env steps") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} is not accepted: the step budget must be a positive integer")
    return value


def _count(option: str, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer; give the number of {what}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{option} {value} is not accepted: give at least 1")
        return value

    return parse


def add_task_runner_arguments(parser: argparse.ArgumentParser) -> None:
    from flows.task_runners import TASK_RUNNERS

    parser.add_argument("--task-runner", default="threads", choices=TASK_RUNNERS,
                        help="where tasks run: Prefect's threads (default) or a Dask cluster")
    parser.add_argument("--dask-address", default=None, metavar="tcp://HOST:PORT",
                        help="an existing Dask scheduler (with --task-runner dask); default: a local cluster")
    parser.add_argument("--dask-workers", type=_count("--dask-workers", "Dask worker processes"), default=None,
                        help="worker processes of the local Dask cluster (default: one per core)")


def set_quiet_defaults() -> None:
    """Environment defaults of every entry point (CLI, tests): quiet Prefect, a patient
    start of its temporary server, no analytics, EGL for MuJoCo. Set values win."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("PREFECT_LOGGING_TO_API_BATCH_INTERVAL", "5")
    # gear uses no Prefect blocks: the temporary server skips registering Prefect's block
    # types at each start (2-4 s of its start-up CPU here, beside the CLI's imports)
    os.environ.setdefault("PREFECT_SERVER_REGISTER_BLOCKS_ON_START", "false")
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # no INFO lines through the progress bar
    # one thread count for every library and thread, fixed before torch loads: MKL's
    # dynamic mode would pick its own count by load, and results would then differ
    threads = os.environ.get("GEAR_TORCH_THREADS") or str(max(1, os.cpu_count() or 1))
    os.environ.setdefault("OMP_NUM_THREADS", threads)
    os.environ.setdefault("MKL_NUM_THREADS", threads)
    os.environ.setdefault("MKL_DYNAMIC", "FALSE")


def build_parser() -> argparse.ArgumentParser:
    from gear_core.config import LABELERS
    from gear_core.parts import METHODS
    from infra.plugins import load_part_modules

    load_part_modules()  # methods and parts that $GEAR_PARTS registers are choices too

    parser = argparse.ArgumentParser(prog="gear", description="GEAR: reset-free robot learning from asynchronous human feedback")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="train a policy (a Prefect flow, tracked in MLflow)")
    run.add_argument("--env", default="four_rooms", help="environment (see `gear envs`)")
    run.add_argument("--method", default="gear", choices=list(METHODS))
    run.add_argument("--labeler", default="oracle", choices=LABELERS)
    run.add_argument("--steps", type=_positive_int, default=30_000, help="env-step budget")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--data-dir", default="./gear-data", help="folder or s3://bucket/prefix for shards and labels")
    run.add_argument("--tracking-uri", default=None,
                     help="MLflow tracking URI (default: mlflow.db in the data dir; for an s3:// data dir "
                          "$GEAR_HOME/tracking/<bucket>/<prefix>/mlflow.db, GEAR_HOME defaulting to ~/.local/share/gear; "
                          "a resumed run uses the store its run.json names)")
    run.add_argument("--s3-endpoint-url", default=None, metavar="URL",
                     help="S3 API endpoint for an s3:// data dir (MinIO, a local S3 server; default: AWS, "
                          "or boto3's AWS_ENDPOINT_URL_S3 variable)")
    run.add_argument("--run-id", default=None, help="resume this run (or name a new one)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config field, e.g. --set policy.updates_per_round=100 (JSON values)")
    run.add_argument("--collectors", type=_count("--collectors", "collectors (robots collecting side by side)"),
                     default=None, help="robots collecting side by side into one learner (default 1, or the resumed run's)")
    add_task_runner_arguments(run)

    from flows.sweep_cli import add_sweep_parser

    add_sweep_parser(sub)

    from flows.data_cli import add_data_parser

    add_data_parser(sub)

    from flows.export_cli import add_export_parser

    add_export_parser(sub)

    sub.add_parser("envs", help="list the environments")

    label = sub.add_parser("label", aliases=["labels"], help="labelling tools: the local page, the crowd report")
    label_sub = label.add_subparsers(dest="label_command", required=True)
    serve = label_sub.add_parser("serve", help="serve the local labelling page for a run")
    serve.add_argument("--run-id", required=True)
    serve.add_argument("--data-dir", default="./gear-data")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8765)
    serve.add_argument("--token", default=None, help="access token (default: a random one, printed)")
    from flows.labels_cli import add_report_parser

    add_report_parser(label_sub)
    return parser


def _parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r} is not KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if isinstance(value, list):
            value = tuple(value)
        out[key.strip()] = value
    return out


def cmd_run(args) -> int:
    from flows.run_progress import RunProgress, start_prefect_server_early

    overrides = _parse_overrides(args.set)
    if args.collectors is not None:
        overrides["collectors"] = args.collectors
    with RunProgress(f"{args.env}/{args.method}", args.steps) as progress:
        server = start_prefect_server_early()  # beside the imports and checks below
        progress.status("loading torch, Prefect and MLflow")
        from flows.gear_flow import build_config, check_resumable, gear_run_flow
        from flows.task_runners import make_task_runner
        from infra.blob_store import open_store
        from infra.tracking import check_tracking_uri, prepare_tracking_store
        from tasks.labels import check_label_settings

        progress.status("checking the run")
        build_config(args.env, args.method, args.labeler, args.steps, args.seed, overrides)  # fail before any work
        check_label_settings(args.labeler)  # GEAR_MTURK_* values too
        check_tracking_uri(args.tracking_uri)
        runner = make_task_runner(args.task_runner, args.dask_address, args.dask_workers)  # an unreachable cluster fails here
        open_store(args.data_dir, endpoint_url=args.s3_endpoint_url)  # an unusable data dir fails here, with its name
        check_resumable(args.data_dir, args.run_id, args.tracking_uri, args.s3_endpoint_url)  # a corrupt file: here
        if args.tracking_uri:
            prepare_tracking_store(args.tracking_uri)
        progress.status("starting Prefect")
        server.wait()
        progress.status("starting the run")
        summary = gear_run_flow.with_options(task_runner=runner)(
            env=args.env, method=args.method, labeler=args.labeler, steps=args.steps, seed=args.seed,
            data_dir=args.data_dir, tracking_uri=args.tracking_uri, run_id=args.run_id, overrides=overrides,
            s3_endpoint_url=args.s3_endpoint_url)
    print(f"run id:            {summary['run_id']}")
    print(f"MLflow run id:     {summary['mlflow_run_id']}")
    print(f"success from rho0: {summary['final_success_rate']:.2f} (95% interval {summary['final_success_low']:.2f}-"
          f"{summary['final_success_high']:.2f} over {summary['eval_episodes']} episodes, at {summary['env_steps']} env steps)")
    modes = [(name, summary.get(key, float("nan"))) for name, key in
             (("greedy", "final_greedy_success_rate"), ("greedy with memory", "final_memory_success_rate"))]
    if any(v == v for _, v in modes):  # nan where not evaluated
        print("  the same checkpoint: " + ", ".join(f"{name} {v:.2f}" for name, v in modes if v == v))
    print(f"labels used:       {summary['labels_used']}")
    print(f"browse the run:    {summary['ui_command']}")
    return 0


def cmd_envs(args) -> int:
    from envs import available_envs, make_env

    for name in available_envs():
        s = make_env(name).spec_
        print(f"{name:12s} state {s.state_dim}-d, {s.n_actions} actions, episodes of {s.episode_length} steps")
    return 0


def cmd_label_serve(args) -> int:
    from infra.label_web import serve_forever

    return serve_forever(data_dir=args.data_dir, run_id=args.run_id, host=args.host, port=args.port, token=args.token)


def main(argv: list[str] | None = None) -> int:
    set_quiet_defaults()
    try:
        parser = build_parser()
    except ImportError as exc:  # a module $GEAR_PARTS names
        print(f"gear: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return cmd_run(args)
        if args.command == "envs":
            return cmd_envs(args)
        if args.command == "sweep":
            from flows.sweep_cli import cmd_sweep

            return cmd_sweep(args)
        if args.command == "export":
            from flows.export_cli import cmd_export

            return cmd_export(args)
        if args.command == "data":
            from flows.data_cli import cmd_data

            return cmd_data(args)
        if args.command in ("label", "labels") and args.label_command == "serve":
            return cmd_label_serve(args)
        if args.command in ("label", "labels") and args.label_command == "report":
            from flows.labels_cli import cmd_labels_report

            return cmd_labels_report(args)
    except (ValueError, FileExistsError) as exc:
        print(f"gear: error: {exc}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":
    from flows.entry import main as supervised_main  # no process outlives the command
    sys.exit(supervised_main(cli=main))
