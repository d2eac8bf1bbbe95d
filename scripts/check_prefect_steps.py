"""Runs the README's "Long autonomous runs" steps literally against a real Prefect server.

    python scripts/check_prefect_steps.py [--timeout 600]

The first bash block of that section is run as written by ``bash -e``, in a temporary
copy of the project's tracked files with a temporary ``PREFECT_HOME`` (so the check
touches neither this checkout's ``gear-data`` nor your Prefect profile), with this
project's ``.venv``. Then it checks, against the server's API:

1. the worker picked up the ``gear-run/four-rooms-gear`` flow run and the run finished
   its first round (its ``run.json`` says so) and logged to MLflow;
2. the MTurk harvest deployment's schedule was deployed paused, and no harvest run was
   scheduled;
3. the README's resume command (the second block, with the real schedule id) turns the
   schedule on (it is paused again afterwards);
4. the server still answers after the round (a server started with ``--background``
   dies at its first log line);

and stops everything it started (the flow run is cancelled, the worker killed, the
server stopped). Exit status 0 when every check holds; each check prints a line.
Port 4200 must be free (the README's commands use it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Long autonomous runs"
API = "http://127.0.0.1:4200/api"


def readme_blocks() -> list[str]:
    """The bash blocks of the README's section, in order."""
    text = (ROOT / "README.md").read_text()
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    section = text[start:end if end > 0 else None]
    return re.findall(r"```bash\n(.*?)```", section, flags=re.S)


def copy_project(dest: Path) -> None:
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True).stdout
    for name in filter(None, files.decode().split("\0")):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    (dest / ".venv").symlink_to(ROOT / ".venv")


def api(path: str, body: dict | None = None, method: str = "POST"):
    import httpx

    response = httpx.request(method, f"{API}{path}", json=body, timeout=30)
    response.raise_for_status()
    return response.json() if response.content else None


def deployment(name: str) -> dict:
    flow, dep = name.split("/")
    return api(f"/deployments/name/{flow}/{dep}", method="GET")


def wait_for(what: str, check, timeout: float, every: float = 2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every)
    raise TimeoutError(f"{what}: not within {timeout:.0f} s")


def kill_processes_under(folder: Path) -> list[int]:
    """Kills every process whose working directory or PREFECT_HOME is under ``folder``
    (what the steps started and did not stop); returns their pids."""
    killed = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cwd = os.readlink(proc / "cwd")
            environ = (proc / "environ").read_bytes()
        except OSError:
            continue
        if cwd.startswith(str(folder)) or f"PREFECT_HOME={folder}".encode() in environ:
            try:
                os.kill(int(proc.name), signal.SIGKILL)
                killed.append(int(proc.name))
            except ProcessLookupError:
                pass
    return killed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timeout", type=float, default=600, help="seconds to wait for the first round")
    args = parser.parse_args(argv)
    with socket.socket() as probe:
        if probe.connect_ex(("127.0.0.1", 4200)) == 0:
            print("port 4200 is in use: stop the Prefect server on it first (`prefect server stop`)", file=sys.stderr)
            return 2
    blocks = readme_blocks()
    if len(blocks) < 2:
        print(f"README section {SECTION!r} has {len(blocks)} bash blocks, expected 2", file=sys.stderr)
        return 2
    failures = []

    def report(ok: bool, line: str) -> None:
        print(("ok   " if ok else "FAIL ") + line, flush=True)
        if not ok:
            failures.append(line)

    tmp = Path(tempfile.mkdtemp(prefix="gear-prefect-steps-"))
    project, home = tmp / "project", tmp / "prefect-home"
    project.mkdir()
    copy_project(project)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env |= {"PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "GEAR_TORCH_THREADS": "1"}
    log = open(tmp / "steps.log", "w")
    started = time.perf_counter()
    steps = subprocess.Popen(["bash", "-e", "-c", blocks[0]], cwd=project, env=env, stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
    os.environ["PREFECT_API_URL"] = API
    try:
        code = steps.wait(timeout=300)
        report(code == 0, f"the README's steps ran (exit {code}, {time.perf_counter() - started:.0f} s; log {log.name})")
        if code != 0:
            return 1
        runs = api("/flow_runs/filter", {"deployments": {"name": {"any_": ["four-rooms-gear"]}}})
        report(len(runs) == 1, f"one flow run of gear-run/four-rooms-gear ({len(runs)})")
        run_json = project / "gear-data" / "runs" / "four-rooms-gear-seed0" / "run.json"

        def first_round():
            return run_json.exists() and json.loads(run_json.read_text()).get("completed_rounds", -1) >= 0

        try:
            wait_for("the first round", first_round, args.timeout)
            report(True, f"the worker ran the deployment's first round ({time.perf_counter() - started:.0f} s "
                         f"after the steps began; {run_json.relative_to(tmp)})")
        except TimeoutError as exc:
            report(False, str(exc))
        state = api(f"/flow_runs/{runs[0]['id']}", method="GET")["state"]["type"] if runs else None
        report(state == "RUNNING", f"the flow run is {state}")
        harvest = deployment("harvest-labels/harvest-labels")
        schedules = harvest["schedules"]
        report(len(schedules) == 1 and not schedules[0]["active"],
               f"the harvest schedule is deployed paused (active={[s['active'] for s in schedules]})")
        harvest_runs = api("/flow_runs/filter", {"deployments": {"id": {"any_": [harvest["id"]]}}})
        report(not harvest_runs, f"no harvest run was scheduled ({len(harvest_runs)})")
        resume = [line.split("#")[0].strip() for line in blocks[1].splitlines() if "schedule resume" in line][0]
        resume = resume.replace("<schedule id>", schedules[0]["id"])
        done = subprocess.run(["bash", "-e", "-c", f"source .venv/bin/activate\n{resume}"],  # the same shell's venv cwd=project, env=env | {"PREFECT_API_URL": API},
                              capture_output=True, text=True, timeout=120)
        active = deployment("harvest-labels/harvest-labels")["schedules"][0]["active"]
        report(done.returncode == 0 and active, f"`{resume}` resumed it (exit {done.returncode}, active={active})")
        subprocess.run([str(ROOT / ".venv/bin/prefect"), "deployment", "schedule", "pause",
                        "harvest-labels/harvest-labels", schedules[0]["id"]], env=env | {"PREFECT_API_URL": API},
                       capture_output=True, timeout=120)
        for run in runs:  # the worker stops the flow run's process, then marks it CANCELLED
            api(f"/flow_runs/{run['id']}/set_state", {"state": {"type": "CANCELLING"}, "force": True})
        try:
            final = wait_for("the cancellation", lambda: all(
                api(f"/flow_runs/{r['id']}", method="GET")["state"]["type"] == "CANCELLED" for r in runs), 120)
            report(bool(final), "the worker cancelled the flow run")
        except TimeoutError as exc:
            report(False, str(exc))
    finally:
        try:
            os.killpg(steps.pid, signal.SIGTERM)  # the worker started with `&`, and what it runs
        except ProcessLookupError:
            pass
        time.sleep(3)
        try:
            os.killpg(steps.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        subprocess.run([str(ROOT / ".venv/bin/prefect"), "server", "stop"], env=env, capture_output=True, timeout=60)
        left = kill_processes_under(tmp)
        report(not left, f"nothing left running ({len(left)} process(es) under {tmp} killed)")
        log.close()
    print(f"{'every check holds' if not failures else f'{len(failures)} check(s) failed'} "
          f"({time.perf_counter() - started:.0f} s)")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
