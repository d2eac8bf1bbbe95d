"""``gear data``: every run of every env at once (``infra.datasets``).

    gear data --data-dir ./gear-data                          # runs, envs, rows, columns
    gear data --data-dir ./gear-data --env locobot --kind evaluations
    gear data --data-dir ./gear-data --out all-trajectories.parquet   # one file of every row

Wire it into a parser with ``add_data_parser(subparsers)``; ``cmd_data(args)`` runs it.
"""

from __future__ import annotations

import argparse
import json
import textwrap


def add_data_parser(subparsers) -> argparse.ArgumentParser:
    """Adds the ``data`` sub-command to ``subparsers`` (an argparse sub-parser set)."""
    from infra.datasets import KINDS

    parser = subparsers.add_parser("data", help="every run of every env as one table: a summary, or one Parquet file")
    parser.add_argument("--data-dir", default="./gear-data", help="folder or s3://bucket/prefix holding the runs")
    parser.add_argument("--kind", default="trajectories", choices=KINDS, help="which files (default: trajectories)")
    parser.add_argument("--env", default=None, help="only the runs of this env")
    parser.add_argument("--out", default=None, metavar="FILE.parquet",
                        help="write every row (all columns of all envs) to this Parquet file")
    parser.add_argument("--s3-endpoint-url", default=None, metavar="URL", help="S3 API endpoint for an s3:// data dir")
    return parser


def cmd_data(args) -> int:
    from infra.datasets import dataset, write_combined

    data = dataset(args.data_dir, args.kind, args.env, args.s3_endpoint_url)
    runs = summary(data)
    total = sum(r["rows"] for r in runs.values())
    envs = sorted({str(r["env"]) for r in runs.values()})
    print(f"{args.kind}: {len(runs)} run(s), {len(envs)} env(s) ({', '.join(envs)}), {total} rows, "
          f"{len(data.schema.names)} columns")
    for run_id, r in runs.items():
        print(f"  {run_id:40s} {str(r['env']):12s} {r['files']:5d} files {r['rows']:9d} rows")
    print("columns: " + textwrap.fill(", ".join(data.schema.names), width=100, subsequent_indent="  "))
    if args.out:
        written = write_combined(data, args.out)
        print(f"wrote {written} rows to {args.out}")
    return 0


def summary(data) -> dict[str, dict]:
    """Per run: env, files and rows (from the files' footers: no rows are read)."""
    from infra.shards import METADATA_KEY

    envs = json.loads(data.schema.metadata[METADATA_KEY])["runs"]
    out: dict[str, dict] = {run_id: {"env": env, "files": 0, "rows": 0} for run_id, env in envs.items()}
    for fragment in data.get_fragments():
        run = out[fragment.path.rsplit("/", 3)[-3]]  # .../runs/<run id>/<kind>/<file>
        run["files"] += 1
        run["rows"] += fragment.count_rows()
    return out
