"""The ``gear`` command's entry: a thin supervisor, so no process outlives the command.

``gear ARGS`` runs ``python -m flows.cli ARGS`` as its child, under
:func:`infra.process_guard.supervise`: whatever the CLI starts (Prefect's temporary API
server, Dask workers, an ``mlflow server``) dies with the ``gear`` process however that
ends (normal exit, exception, SIGTERM, ^C, SIGKILL of the ``gear`` PID or of the CLI
process). The child keeps the terminal, stdin, stdout and stderr; ``gear`` ends with
the CLI's exit code, or dies of the signal the CLI died of.

Only the standard library is imported here (no torch, Prefect or MLflow): the
supervisor costs one small Python process. ``GEAR_NO_SUPERVISOR=1``, a platform other
than Linux, or a kernel without child subreapers run the CLI in this process instead,
as before.
"""

from __future__ import annotations

import os
import sys

SUPERVISED_VAR = "GEAR_SUPERVISED"  # set by the supervisor for its child: "FD:PIPE-INODE"


def _child_command(from_module: bool) -> list[str]:
    import subprocess

    flags = subprocess._args_from_interpreter_flags()  # -X, -W, -O, -B, ... as this interpreter's
    # The console script does not put the working folder on sys.path; `-m` does, so the
    # child of `gear` gets -P (a ./flows or ./tasks folder must not shadow the package).
    # `python -m flows.cli` itself has it there: its child resolves imports the same way.
    if not from_module and "-P" not in flags:
        flags.append("-P")
    return [sys.executable, *flags, "-m", "flows.cli"]


def main(argv: list[str] | None = None, *, cli=None) -> int:
    """``gear``: supervise the CLI (``cli``, default ``flows.cli.main``) in a child, or,
    in that child, run it with the watch on the supervisor started. For the console
    script and ``python -m flows.cli``; Python callers (the tests) call
    ``flows.cli.main``, in their own process."""
    args = list(sys.argv[1:] if argv is None else argv)
    token = os.environ.pop(SUPERVISED_VAR, None)  # popped: the CLI's own children never see it
    if sys.platform.startswith("linux"):
        from infra import process_guard

        if token is not None and process_guard.exit_with_supervisor(token):
            return _run_cli(cli, args)  # the supervised CLI
        if not os.environ.get("GEAR_NO_SUPERVISOR"):
            code = process_guard.supervise([*_child_command(cli is not None), *args], dict(os.environ),
                                           SUPERVISED_VAR)
            if code is not None:
                return code
            # None: no child subreaper on this kernel, nothing to gain from a child
    return _run_cli(cli, args)


def _run_cli(cli, args: list[str]) -> int:
    if cli is None:
        from flows.cli import main as cli
    return cli(args)
