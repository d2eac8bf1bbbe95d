"""Where `make test` spends its CPU: a fresh clone's `make test`, timed, with every
process below it sampled from /proc (4 times a second) and its CPU time summed by kind
(test process, Prefect server, Dask worker, MLflow server, `gear` CLI, install step...).

The suite is CPU-bound on this 2-core machine (about 1.8 cores busy on average), so its
wall time follows the CPU its processes burn; this says which to cut.

    .venv/bin/python bench/suite_cpu.py                 # clones this checkout's HEAD
    .venv/bin/python bench/suite_cpu.py --pytest-args=--durations=30 --top 20  # "=": the value starts with --

Processes that live less than a sampling interval are missed (their CPU is small).
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from infra.process_guard import descendants  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
# (needle in the command line, kind), first match wins
KINDS = [
    ("prefect.server.api.server", "Prefect API server"),
    ("mlflow server", "MLflow server"),
    ("mlflow/server", "MLflow server (uvicorn)"),
    ("multiprocessing.spawn", "Dask LocalCluster worker"),
    ("dask scheduler", "dask scheduler (CLI)"),
    ("dask worker", "dask worker (CLI)"),
    ("-m flows.cli", "gear CLI"),
    ("bin/gear", "gear supervisor"),
    ("tests.crash_runner", "crash-suite run"),
    ("exec(eval(sys.stdin.readline()))", "pytest-xdist test process"),
    ("-m pytest", "pytest controller"),
    ("warm_bytecode", "install: bytecode"),
    ("uv pip", "install: uv"),
    ("pip install", "install: pip"),
    ("empty_store_template", "install: MLflow store template"),
    ("chrom", "Chromium"),
    ("playwright", "Playwright driver"),
]


def kind_of(command: str) -> str:
    return next((kind for needle, kind in KINDS if needle in command), "other: " + command[:60])


def cpu_and_command(pid: int) -> tuple[float, str] | None:
    """(CPU seconds, command line) of a process, None once it is gone."""
    try:
        data = Path(f"/proc/{pid}/stat").read_bytes()
        command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return None
    fields = data[data.rindex(b")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / TICK, command


class Sampler(threading.Thread):
    """Every process below ``root`` (the supervisor's own /proc walk), its last CPU reading."""

    def __init__(self, root: int, interval_s: float = 0.25):
        super().__init__(daemon=True)
        self.root, self.interval_s = root, interval_s
        self.seen: dict[tuple[int, int], list] = {}  # (pid, start time) -> [command, cpu s]
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            for pid, (_, start) in descendants(self.root).items():
                got = cpu_and_command(pid)
                if got is not None:
                    entry = self.seen.setdefault((pid, start), [got[1], got[0]])
                    entry[0], entry[1] = entry[0] or got[1], got[0]
            self.stop.wait(self.interval_s)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", default=str(Path(__file__).resolve().parents[1]), help="the repository to clone")
    parser.add_argument("--pytest-args", default="", help="PYTEST_ARGS for make test")
    parser.add_argument("--top", type=int, default=12, help="the heaviest single processes to list")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="suite-cpu-") as tmp:
        clone = Path(tmp) / "clone"
        subprocess.run(["git", "clone", "-q", args.source, str(clone)], check=True)
        head = subprocess.run(["git", "-C", str(clone), "log", "--oneline", "-1"], capture_output=True, text=True,
                              check=True).stdout.strip()
        started = time.perf_counter()
        with open(Path(tmp) / "make-test.log", "wb") as log:
            proc = subprocess.Popen(["make", "test", f"PYTEST_ARGS={args.pytest_args}"], cwd=clone, stdout=log,
                                    stderr=subprocess.STDOUT)
            sampler = Sampler(proc.pid)
            sampler.start()
            code = proc.wait()
        wall = time.perf_counter() - started
        sampler.stop.set()
        sampler.join()
        tail = (Path(tmp) / "make-test.log").read_text(errors="replace").strip().splitlines()[-3:]
    by_kind, count = collections.Counter(), collections.Counter()
    for command, cpu in sampler.seen.values():
        by_kind[kind_of(command)] += cpu
        count[kind_of(command)] += 1
    total = sum(by_kind.values())
    print(f"{head}: make test exited {code} after {wall:.0f} s of wall ({wall / 60:.1f} min); "
          f"CPU below it {total:.0f} s ({total / wall:.2f} cores on average)")
    print("\n".join(f"  {line}" for line in tail))
    print("\n| kind | CPU s | share | processes |\n|---|---|---|---|")
    for kind, cpu in by_kind.most_common():
        print(f"| {kind} | {cpu:.0f} | {cpu / total:.0%} | {count[kind]} |")
    print(f"\nheaviest {args.top} processes:")
    for command, cpu in sorted(sampler.seen.values(), key=lambda e: -e[1])[:args.top]:
        print(f"  {cpu:6.1f} s  {command[:140]}")
    return code


if __name__ == "__main__":
    sys.exit(main())
