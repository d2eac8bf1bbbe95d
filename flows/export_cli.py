"""``gear export``: hands out a run's deployable policy (or the one of a given round).

The deployable checkpoint is the one the run's evaluations chose (best lower 95% bound
of success from rho_0, ties to the later; ``tasks.publish``). The file written is a
policy checkpoint with the acting weights only (no optimiser state), loadable with
``infra.checkpoints.policy_from_bytes``; the same policy is in the MLflow registry as
``models:/gear-<env>-<method>@run-<run id>``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_export_parser(sub) -> None:
    export = sub.add_parser("export", help="write a run's deployable policy checkpoint to a file",
                            description=__doc__.split("\n\n")[0])
    export.add_argument("--run-id", required=True)
    export.add_argument("--data-dir", default="./gear-data")
    export.add_argument("--round", type=int, default=None,
                        help="the policy of this round instead of the deployable one")
    export.add_argument("--out", default=None, help="file to write (default: <run id>-policy-<round>.pt)")
    export.add_argument("--s3-endpoint-url", default=None, help=argparse.SUPPRESS)


def deployable_choice(ctx) -> dict | None:
    """The deployable choice recorded by the run's latest evaluation, or None."""
    from tasks.publish import previous_deployable

    completed = int((ctx.store.read_state() or {}).get("completed_rounds", -1))
    return previous_deployable(ctx, completed + 1)


def cmd_export(args) -> int:
    from flows.gear_flow import load_run_context
    from infra.checkpoints import policy_to_bytes
    from tasks.models import checkpoint_rounds, latest_key, load_latest_policy

    ctx = load_run_context(args.data_dir, args.run_id, args.s3_endpoint_url)
    choice = None
    if args.round is None:
        choice = deployable_choice(ctx)
        if choice is None:
            raise ValueError(f"run {args.run_id!r} has no evaluated policy yet (no deployable choice recorded); "
                             "give --round N to export the policy of round N")
        round_index = int(choice["round"])
    else:
        round_index = args.round
    found = latest_key(ctx, "policy", upto_round=round_index)
    if found is None or (args.round is not None and found[0] != args.round):
        rounds = [r for r, _ in checkpoint_rounds(ctx, "policy")]
        accepted = f"accepted: {rounds[0]}..{rounds[-1]}" if rounds else "it has no policy checkpoint yet"
        raise ValueError(f"--round {args.round}: run {args.run_id!r} has no policy checkpoint of that round; {accepted}")
    policy, ck = load_latest_policy(ctx, upto_round=round_index, with_checkpoint=True)
    out = Path(args.out or f"{args.run_id}-policy-{found[0]:06d}.pt")
    if out.exists():
        raise FileExistsError(f"--out {out}: the file exists; give another name or remove it")
    out.write_bytes(policy_to_bytes(policy, None, ctx.config.env, ctx.config.policy, int(ck["seed"])))
    print(f"wrote {out}: policy of round {found[0]}" + (
        f" (the deployable one: success {choice['eval_success_rate']:.2f}, lower 95% bound "
        f"{choice['eval_success_low']:.2f}, at {choice['env_steps']} env steps; registered as {choice['model_uri']})"
        if choice else ""))
    return 0
