"""Benchmark: kill -9 a real `gear run` at random moments, resume it, compare with the
same run left alone (issue 14's random soak).

    .venv/bin/python bench/crash_soak.py --trials 20 --out bench/results/crash_soak.json

One uninterrupted reference run first (its wall time T); then each trial starts the
same run in a fresh data dir, sends SIGKILL to the `gear` process (the PID started,
not its group) at a moment drawn uniformly from [3 s, 0.95 T] (seeded), waits up to
10 s for the killed run's processes to be gone (zombies not counted), resumes it to
the end with a new `gear run`, and compares it with the reference
(``infra.run_diff``: shards, checkpoints, requests, labels, every MLflow metric at
every step once with equal values, one FINISHED run). It also counts processes of the
killed run left alive (the temporary Prefect server included). Every process uses
one torch thread, so runs are deterministic and comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RUN_ARGS = ["run", "--env", "four_rooms", "--seed", "11", "--steps", "3000", "--run-id", "soak",
            "--set", "round_steps=500", "--set", "warmup_steps=500", "--set", "eval_every_rounds=2",
            "--set", "policy.updates_per_round=200", "--set", "labels_per_round=40"]


def descendants(pid: int) -> set[tuple[int, str]]:
    """(pid, start time) of every process below ``pid``."""
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    for child in fh.read().split():
                        c = int(child)
                        out.add((c, _start_time(c)))
                        todo.append(c)
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


def _stat_field(pid: int, index: int) -> str:
    """Field ``index`` of /proc/<pid>/stat after the command name (0: state, 19: start time)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[index]
    except FileNotFoundError:
        return ""


def _start_time(pid: int) -> str:
    return _stat_field(pid, 19)


def alive(procs: set[tuple[int, str]]) -> list[int]:
    """Those still running (a zombie, dead and waiting to be reaped, is not)."""
    return [p for p, start in procs if start and _start_time(p) == start and _stat_field(p, 0) not in ("Z", "X", "")]


def gear(args: list[str], log: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen([str(ROOT / ".venv" / "bin" / "gear"), *args], stdout=log.open("ab"),
                            stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    parser.add_argument("--work", default="/tmp/gear-crash-soak")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "crash_soak.json"))
    args = parser.parse_args()

    from infra.run_diff import diff_runs

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, GEAR_TORCH_THREADS="1", PREFECT_SERVER_ANALYTICS_ENABLED="false", MUJOCO_GL="egl")
    env.pop("PREFECT_API_URL", None)  # each run starts its own temporary Prefect server, as a user's would
    ref = work / "reference"
    if not (ref / "runs" / "soak" / "run.json").exists():
        started = time.perf_counter()
        assert gear(RUN_ARGS + ["--data-dir", str(ref)], work / "reference.log", env).wait() == 0
        ref_seconds = time.perf_counter() - started
        (work / "reference.seconds").write_text(str(ref_seconds))
    ref_seconds = float((work / "reference.seconds").read_text())
    rng = random.Random(args.seed)
    trials = []
    for i in range(args.trials):
        data = work / f"trial-{i:02d}"
        log = work / f"trial-{i:02d}.log"
        kill_at = rng.uniform(3.0, 0.95 * ref_seconds)
        proc = gear(RUN_ARGS + ["--data-dir", str(data)], log, env)
        tree: set = set()
        deadline = time.perf_counter() + kill_at
        while time.perf_counter() < deadline and proc.poll() is None:
            tree |= descendants(proc.pid)
            time.sleep(0.2)
        killed = proc.poll() is None
        if killed:
            tree |= descendants(proc.pid)
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        killed_at = time.perf_counter()
        while alive(tree) and time.perf_counter() - killed_at < 10.0:  # the run's own clean-up, at most 10 s
            time.sleep(0.1)
        clean_s = time.perf_counter() - killed_at
        left = alive(tree)
        for p in left:  # do not let one trial's leftovers slow the next
            with _quiet():
                os.kill(p, signal.SIGKILL)
        resumed = gear(RUN_ARGS + ["--data-dir", str(data)], log, env).wait()
        diff = diff_runs(str(ref), str(data), "soak")
        state = json.loads((data / "runs" / "soak" / "run.json").read_text())
        trials.append({"trial": i, "kill_at_s": round(kill_at, 1), "killed": killed, "resume_exit": resumed,
                       "left_alive": len(left), "processes": len(tree), "cleaned_in_s": round(clean_s, 2), "same": diff.same, "differences": diff.differences[:10],
                       "metric_points": diff.metric_points, "completed_rounds": state.get("completed_rounds")})
        print(f"trial {i:2d}: kill at {kill_at:5.1f} s  killed={killed}  {len(tree)} processes, "
              f"{len(left)} alive after 10 s (all gone in {clean_s:.1f} s)  "
              f"resume exit={resumed}  {diff}", flush=True)
    same = sum(t["same"] for t in trials)
    killed = sum(t["killed"] for t in trials)
    orphans = sum(t["left_alive"] for t in trials)
    summary = {"reference_seconds": ref_seconds, "trials": len(trials), "killed": killed, "identical": same,
               "processes_left_alive": orphans, "run_args": RUN_ARGS, "results": trials}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=1))
    print(f"\n{same}/{len(trials)} resumed runs identical to the reference ({killed} killed mid-run); "
          f"{orphans} processes left alive after the kills; reference run {ref_seconds:.0f} s")
    return 0 if same == len(trials) else 1


class _quiet:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] in (ProcessLookupError, PermissionError)


if __name__ == "__main__":
    sys.exit(main())
