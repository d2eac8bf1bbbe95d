"""A crash-test driver: one process imports gear once, then forks a fresh child for
every attempt of a run, so that killing and resuming a run twenty times costs twenty
runs, not twenty interpreter start-ups.

The uninterrupted reference run (a child too) writes down the modules it imported; the
driver imports them before it forks the crashing children, so that what a run imports
lazily (torch's compiler stack on the first optimiser, MLflow's SQL store, matplotlib)
is not imported again by every child. Each child runs the real ``gear`` command line
(``flows.cli.main``) and is killed by the crash point it reaches (``infra.crash_points``:
SIGKILL, no cleanup); the next child resumes the run from what the killed one left in
storage and MLflow. The driver only forks and waits: it has run nothing itself, so no
child inherits any state but the imported modules.

    python -m tests.crash_runner --out result.json --once-dir DIR --points a,b,c \\
        --reference-args "run ... --data-dir REF" -- run ... --data-dir CRASHED
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import sys
import time
import traceback


def run_child(argv: list[str], env: dict[str, str], modules_out: str | None = None) -> int:
    """``gear <argv>`` in a forked child; its exit code (minus the signal that killed it).
    With ``modules_out``, the child writes there the names of the modules it had imported."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: the real CLI, then out without running the parent's atexit
        code = 1
        try:
            os.environ.update(env)
            from flows.cli import main

            code = main(argv)
            if modules_out:
                with open(modules_out, "w") as fh:
                    json.dump(list(sys.modules), fh)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def preimport(modules_file: str) -> int:
    """Imports, in the order the reference run did, the modules it had imported; how many
    were imported here (one that does not import on its own is left to the children)."""
    if not os.path.exists(modules_file):
        return 0
    with open(modules_file) as fh:
        names = [n for n in json.load(fh) if n not in sys.modules and n != "__main__"]
    count = 0
    for name in names:
        try:
            importlib.import_module(name)
            count += 1
        except (Exception, SystemExit):  # a private or platform-only module: the child imports it itself
            pass
    return count


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--once-dir", required=True)
    parser.add_argument("--points", required=True, help="comma-separated crash points")
    parser.add_argument("--reference-args", default=None, help="an uninterrupted run first (a shell-quoted argv)")
    parser.add_argument("--max-attempts", type=int, default=40)
    parser.add_argument("gear_args", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    gear_args = args.gear_args[1:] if args.gear_args[:1] == ["--"] else args.gear_args

    import flows.cli  # noqa: F401  everything a run imports, once, before any fork
    import flows.gear_flow  # noqa: F401

    result: dict = {"reference": None, "attempts": [], "preimported": 0}
    if args.reference_args:
        t = time.perf_counter()
        modules_out = args.out + ".modules.json"
        result["reference"] = {"exit": run_child(shlex.split(args.reference_args), {}, modules_out),
                               "seconds": time.perf_counter() - t}
        result["preimported"] = preimport(modules_out)
    env = {"GEAR_CRASH_AT": args.points, "GEAR_CRASH_ONCE_DIR": args.once_dir}
    os.makedirs(args.once_dir, exist_ok=True)
    for _ in range(args.max_attempts):
        before = set(os.listdir(args.once_dir))
        t = time.perf_counter()
        code = run_child(gear_args, env)
        fired = sorted(n[: -len(".crashed")] for n in set(os.listdir(args.once_dir)) - before)
        result["attempts"].append({"exit": code, "fired": fired, "seconds": time.perf_counter() - t})
        if code != -9:
            break
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
