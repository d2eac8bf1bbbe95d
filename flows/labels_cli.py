"""``gear labels report``: the annotator and cost report of a run's MTurk labels.

    gear labels report --run-id RUN_ID --data-dir ./gear-data            # print it (Markdown)
    gear labels report --run-id RUN_ID --out ./report                    # and write report.md + workers.csv
    gear labels report --run-id RUN_ID --log                             # and log them to the run's MLflow run

Read from the run's store (``infra.crowd_report``): no MTurk call, no credentials needed
unless the data dir is on S3. ``gear label ...`` and ``gear labels ...`` are one command.
"""

from __future__ import annotations

import os


def add_report_parser(label_subparsers) -> None:
    """Adds ``report`` to the ``label`` / ``labels`` sub-commands."""
    report = label_subparsers.add_parser("report", help="annotator and cost report of a run's MTurk labels")
    report.add_argument("--run-id", required=True)
    report.add_argument("--data-dir", default="./gear-data", help="folder or s3://bucket/prefix holding the run")
    report.add_argument("--s3-endpoint-url", default=None, metavar="URL", help="S3 API endpoint for an s3:// data dir")
    report.add_argument("--out", default=None, metavar="DIR", help="also write report.md and workers.csv here")
    report.add_argument("--log", action="store_true",
                        help="also log labels/report.md and labels/workers.csv to the run's MLflow run")


def cmd_labels_report(args) -> int:
    from infra.blob_store import open_store
    from infra.crowd_report import crowd_report, log_report, records_requester
    from infra.mturk_client import MTurkRequester, mturk_config_from_environment
    from infra.shards import RunStore

    run = RunStore(open_store(args.data_dir, endpoint_url=args.s3_endpoint_url), args.run_id)
    state = run.read_state()
    if state is None and not MTurkRequester.created_hits(run):
        raise ValueError(f"no run {args.run_id!r} under {run.store.url}: give the --run-id and --data-dir "
                         "of a run (see `gear data --data-dir ...`)")
    report = crowd_report(run, records_requester(mturk_config_from_environment()))
    print(report.markdown())
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "report.md"), "w") as fh:
            fh.write(report.markdown())
        with open(os.path.join(args.out, "workers.csv"), "wb") as fh:
            fh.write(report.workers_csv())
        print(f"wrote {os.path.join(args.out, 'report.md')} and workers.csv")
    if args.log:
        if state is None:
            raise ValueError(f"run {args.run_id!r} has no run.json, so no MLflow run to log to; drop --log")
        from infra.tracking import client_for

        log_report(client_for(state["tracking_uri"]), state["mlflow_run_id"], report)
        print(f"logged labels/report.md and labels/workers.csv to MLflow run {state['mlflow_run_id']}")
    return 0
