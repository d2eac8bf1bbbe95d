"""GEAR on Four Rooms with crowd labels vs oracle labels, at the same budget.

The crowd: simulated MTurk workers (by default 20% spammers, the rest careful) that
answer HITs through the local MTurk-compatible server, with the HIT images on moto's
S3 server, both started here on 127.0.0.1. The workers run in a background thread and
answer whenever HITs are open, so labels arrive asynchronously, as with people; the
flow never waits for them. The oracle run uses the same env-step budget, seed and
comparisons requested per round.

    GEAR_TORCH_THREADS=1 .venv/bin/python bench/mturk_labels.py --steps 30000 --seed 0 --labelers mturk \
        --keep results/mturk_s0

Prints, for each labeller: success rate from rho_0 (final evaluation), labels stored,
labels that agree with the oracle, dollars committed and spent (rewards and MTurk's
fees), assignments accepted and rejected; and, from the evaluations of every
``--eval-every`` rounds, the env steps, labels and dollars spent at the first checkpoint
at >= 0.9 (dollars-to-90%). Without ``--labels-per-round`` / ``--max-labels`` the env's
label schedule runs (25 a round up to 300 on Four Rooms); ``--set KEY=VALUE`` passes any
other config override.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def crowd_thread(backend, workers, rng, stop: threading.Event, period_s: float = 0.5) -> threading.Thread:
    """Workers pick up open HITs every ``period_s`` until ``stop`` is set."""
    from gear_testing.simulated_workers import work_all

    def loop() -> None:
        while not stop.is_set():
            try:
                work_all(backend, workers, rng)
            except Exception as exc:  # a worker failing must not end the crowd
                logging.getLogger("bench").warning("simulated workers: %s", exc)
            stop.wait(period_s)

    thread = threading.Thread(target=loop, name="simulated-crowd", daemon=True)
    thread.start()
    return thread


def label_agreement(labels, env) -> float:
    from infra.shards import labels_to_arrays

    s_i, s_j, goal, y = labels_to_arrays(labels)
    if len(y) == 0:
        return float("nan")
    truth = env.oracle_distance(s_i, goal) < env.oracle_distance(s_j, goal)
    return float(np.mean(truth == (y == 1)))


def run_one(labeler: str, args, data_dir: str) -> dict:
    from envs import make_env
    from flows.gear_flow import gear_run_flow
    from infra.blob_store import open_store
    from infra.shards import RunStore

    overrides = {"eval_every_rounds": args.eval_every, "eval_episodes": args.eval_episodes, "eval_video_frames": 0}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        overrides[key] = value
    if args.labels_per_round is not None:
        overrides["labels_per_round"] = args.labels_per_round
    if args.max_labels is not None:
        overrides["max_labels"] = args.max_labels
    started = time.time()
    summary = gear_run_flow(env="four_rooms", method="gear", labeler=labeler, steps=args.steps, seed=args.seed,
                            data_dir=data_dir, overrides=overrides)
    run = RunStore(open_store(data_dir), summary["run_id"])
    labels = run.read_labels()
    out = {"labeler": labeler, "success_rate": summary["final_success_rate"], "env_steps": summary["env_steps"],
           "labels": int(len(labels)), "labels_known": int(labels["answer"].isin(["i", "j"]).sum()),
           "label_agreement": label_agreement(labels, make_env("four_rooms")),
           "requested": int(sum(len(run.read_request(r)) for r in run.request_ids())),
           "wall_s": round(time.time() - started, 1), "run_id": summary["run_id"]}
    from label_budget import read_run, summarise  # bench/ is on the path when this runs as a script

    row = read_run(Path(data_dir), summary["run_id"], extra=("mturk_spent_usd",))
    first = summarise(row)
    out.update(first_steps=first["first_steps"], first_labels=first["first_labels"], min_after=first["min_after"],
               curve=first["curve"])
    spent = row["mturk_spent_usd"]
    out["first_spent_usd"] = (max([v for k, v in spent.items() if k <= first["first_steps"]], default=0.0)
                              if first["first_steps"] is not None and labeler == "mturk" else None)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="env-step budget of each run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--labels-per-round", type=int, default=None, help="default: the env's (25 on Four Rooms)")
    parser.add_argument("--max-labels", type=int, default=None,
                        help="cap on comparisons requested (0: none; default: the env's, 300 on Four Rooms)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override (repeatable)")
    parser.add_argument("--labelers", nargs="+", choices=("mturk", "oracle"), default=["mturk", "oracle"])
    parser.add_argument("--eval-every", type=int, default=1, help="evaluate every this many rounds")
    parser.add_argument("--eval-episodes", type=int, default=30, help="most episodes an evaluation runs")
    parser.add_argument("--keep", default=None, help="keep the runs in this folder (default: a temporary one)")
    parser.add_argument("--workers", type=int, default=10, help="simulated workers in the crowd")
    parser.add_argument("--spammers", type=float, default=0.2, help="share of spammers (half random, half left)")
    parser.add_argument("--assignments", type=int, default=1, help="workers per HIT")
    parser.add_argument("--budget-usd", type=float, default=500.0)
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")  # as the CLI: a busy machine
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)

    from envs import make_env
    from infra.blob_store import open_store
    from gear_testing.mturk_server import LocalMTurkServer
    from gear_testing.s3_server import moto_s3_server, s3_store
    from gear_testing.simulated_workers import StoreEyes, make_workforce
    from infra.mturk_client import mturk_source_from_environment
    from infra.shards import RunStore

    n_spam = int(round(args.workers * args.spammers))
    mix = {"careful": args.workers - n_spam, "spammer_random": n_spam - n_spam // 2, "spammer_left": n_spam // 2}
    results = []
    with tempfile.TemporaryDirectory(prefix="gear-bench-mturk-") as scratch, moto_s3_server() as s3_url, \
            LocalMTurkServer() as mturk:
        tmp = args.keep or scratch
        images = s3_store(s3_url, bucket="gear-bench-images")
        # fake credentials for the two local servers only; nothing here talks to AWS
        os.environ.update({"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                           "AWS_DEFAULT_REGION": "us-east-1", "GEAR_MTURK_ENDPOINT": mturk.url,
                           "GEAR_MTURK_IMAGE_STORE": f"s3://{images.bucket}/gear", "GEAR_MTURK_S3_ENDPOINT": s3_url,
                           "GEAR_MTURK_BUDGET_USD": str(args.budget_usd),
                           "GEAR_MTURK_ASSIGNMENTS": str(args.assignments)})
        rng = np.random.default_rng(args.seed)
        env = make_env("four_rooms")
        if "mturk" in args.labelers:
            workers = make_workforce(env, StoreEyes(images), mix, rng)
            stop = threading.Event()
            thread = crowd_thread(mturk.backend, workers, rng, stop)
            try:
                crowd_dir = str(Path(tmp) / "mturk")
                res = run_one("mturk", args, crowd_dir)
            finally:
                stop.set()
                thread.join(timeout=30)
            run = RunStore(open_store(crowd_dir), res["run_id"])
            requester = mturk_source_from_environment(run, env).requester
            reviews = requester.read_reviews(run)
            res.update(requester.costs(run))
            res["accepted_assignments"] = int((reviews["decision"] == "accept").sum()) if len(reviews) else 0
            res["rejected_assignments"] = int(reviews["decision"].isin(["reject", "duplicate"]).sum()) if len(reviews) else 0
            res["rejected_spammer_assignments"] = int(
                (reviews["worker_id"].str.startswith("ASPAMMER") & (reviews["decision"] != "accept")).sum()) \
                if len(reviews) else 0
            res["hits"] = len(requester.created_hits(run))
            res["crowd"] = mix
            results.append(res)
        if "oracle" in args.labelers:
            results.append(run_one("oracle", args, str(Path(tmp) / "oracle")) | {"committed_usd": 0.0, "spent_usd": 0.0})

    schedule = (f"{'the env' + chr(39) + 's' if args.labels_per_round is None else args.labels_per_round} comparisons a round, "
                f"cap {'the env' + chr(39) + 's' if args.max_labels is None else args.max_labels}")
    print(f"\nGEAR on Four Rooms, {args.steps} env steps, seed {args.seed}, {schedule}, overrides {args.set or 'none'}; "
          f"crowd {mix}, {args.assignments} assignment(s) a HIT")
    print(f"{'labeler':8s} {'success':>8s} {'labels':>7s} {'agree':>6s} {'$ spent':>8s} {'$ committed':>12s} "
          f"{'accepted':>9s} {'rejected':>9s} {'wall s':>7s}")
    for r in results:
        print(f"{r['labeler']:8s} {r['success_rate']:8.2f} {r['labels']:7d} {r['label_agreement']:6.2f} "
              f"{r['spent_usd']:8.2f} {r['committed_usd']:12.2f} {r.get('accepted_assignments', 0):9d} "
              f"{r.get('rejected_assignments', 0):9d} {r['wall_s']:7.1f}")
    print(f"\n{'labeler':8s} {'steps to 0.9':>13s} {'labels then':>12s} {'$ then':>8s} {'lowest after':>13s}")
    for r in results:
        f = lambda v, fmt: "-" if v is None else fmt.format(v)  # noqa: E731
        print(f"{r['labeler']:8s} {f(r['first_steps'], '{:.0f}'):>13s} {f(r['first_labels'], '{:.0f}'):>12s} "
              f"{f(r['first_spent_usd'], '{:.2f}'):>8s} {f(r['min_after'], '{:.2f}'):>13s}")
        print("  curve: " + " ".join(f"{s // 1000}k:{v:.2f}" for s, v in r["curve"]))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
