"""No orphans: whatever ``gear`` starts (Prefect's temporary API server above all, Dask
workers) dies with the ``gear`` process, however that ends. Real processes, no mocks:
each test runs the installed ``gear`` script in a session of its own, records its
process tree from /proc as it grows (pid + start time, so a recycled pid is never taken
for a survivor), ends it one way or another, and checks that nothing of the tree, and
nothing of its session, is left running.

The tests' ``gear`` processes all start together, when the first test asks: each
costs the CLI's imports and a Prefect server start, CPU-bound, and side by side on two
cores they take about half as long as one after the other. So that a scenario does not
depend on when its test comes, a watcher thread per process records the tree and does
the scenario's deed (a kill) as soon as the processes it waits for run; the test then
only checks the outcome.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the supervisor is Linux-only")

GEAR = str(Path(sys.executable).parent / "gear")
# the smallest run that goes through the flow: the warm start (round 0) and its evaluation
TINY_RUN = ("run", "--env", "four_rooms", "--method", "gcsl", "--steps", "100", "--set", "warmup_steps=100",
            "--set", "round_steps=100", "--set", "eval_episodes=1", "--set", "policy.updates_per_round=2")
PREFECT_SERVER = "uvicorn --app-dir"  # python -m uvicorn --app-dir .../site-packages --factory prefect.server...
DASK_WORKER = "multiprocessing.spawn"  # a LocalCluster worker: python -c "from multiprocessing.spawn import ..."
START_TIMEOUT_S = 480  # the CLI's imports, the Prefect server (and Dask), side by side on a slow machine
END_TIMEOUT_S = 300  # a whole tiny run, the same
GONE_TIMEOUT_S = 10  # what gear leaves must be gone this soon after it ends


def _stat(pid: int) -> tuple[int, str, int, int] | None:
    """(ppid, state, session id, start time) of ``pid``, None when it does not exist."""
    try:
        data = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    f = data[data.rindex(b")") + 2:].split()
    return int(f[1]), f[0].decode(), int(f[3]), int(f[19])


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _all() -> dict[int, tuple[int, str, int, int]]:
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := _stat(int(name))) is not None:
            out[int(name)] = st
    return out


def _tree(root: int) -> dict[int, int]:
    """pid -> start time of ``root`` and every process below it."""
    procs = _all()
    kids: dict[int, list[int]] = {}
    for pid, st in procs.items():
        kids.setdefault(st[0], []).append(pid)
    out, todo = {}, [root]
    while todo:
        pid = todo.pop()
        if pid in procs and pid not in out:
            out[pid] = procs[pid][3]
            todo.extend(kids.get(pid, ()))
    return out


class Gear:
    """``gear ARGS`` in a new session, output to files (an orphan holding a pipe would
    hang communicate()), no Prefect API URL (so it starts the temporary server), its own
    Prefect home; a thread records its tree and, once a process holding each of
    ``when`` runs below it, calls ``then(self)``."""

    def __init__(self, args: list[str], tmp_path: Path, when: tuple[str, ...] = (), then=None):
        env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API") and k != "GEAR_NO_SUPERVISOR"}
        env |= {"PREFECT_SERVER_ANALYTICS_ENABLED": "false", "MUJOCO_GL": "egl", "GEAR_TORCH_THREADS": "1",
                "PREFECT_HOME": str(tmp_path / "prefect-home")}
        self.out, self.err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
        with open(self.out, "wb") as out, open(self.err, "wb") as err:
            self.proc = subprocess.Popen([GEAR, *args], cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                                         stdout=out, stderr=err, start_new_session=True)
        self.recorded: dict[int, int] = {}  # pid -> start time, everything ever seen below gear
        self.commands: dict[int, str] = {}
        self.error: BaseException | None = None
        self._done = threading.Event()
        threading.Thread(target=self._watch, args=(when, then), daemon=True).start()

    def record(self) -> None:
        for pid, start in _tree(self.proc.pid).items():
            self.recorded[pid] = start
            self.commands[pid] = _cmdline(pid) or self.commands.get(pid, "")

    def seen(self, needle: str) -> list[int]:
        return [pid for pid, command in self.commands.items() if needle in command]

    def _watch(self, when, then) -> None:
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            pending = then is not None
            while self.proc.poll() is None:
                self.record()
                if pending and all(self.seen(needle) for needle in when):
                    time.sleep(0.5)  # let them settle (a fork's exec) and record them once more
                    self.record()
                    then(self)
                    pending = False
                elif pending and time.monotonic() > deadline:
                    raise AssertionError(f"nothing with {when} below gear within {START_TIMEOUT_S} s: {self.log()}")
                time.sleep(0.1)
            if pending:
                raise AssertionError(f"gear ended ({self.proc.returncode}) before {when} ran below it: {self.log()}")
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc
        finally:
            self._done.set()

    def returncode(self) -> int:
        """gear's exit status once it has ended (and its watcher with it)."""
        assert self._done.wait(START_TIMEOUT_S + END_TIMEOUT_S), f"gear still running: {self.log()}"
        if self.error is not None:
            raise self.error
        return self.proc.wait()

    def cli(self) -> int:
        """The CLI process the supervisor runs (its only child)."""
        kids = [pid for pid in _tree(self.proc.pid) if (st := _stat(pid)) and st[0] == self.proc.pid]
        assert len(kids) == 1 and "-m flows.cli" in _cmdline(kids[0]), [_cmdline(pid) for pid in kids]
        return kids[0]

    def alive(self) -> list[str]:
        """What still runs of the recorded processes, or in gear's session (a zombie,
        dead already, does not count)."""
        return [f"{pid}: {_cmdline(pid)[:160]}" for pid, st in _all().items()
                if st[1] not in "ZX" and (self.recorded.get(pid) == st[3] or st[2] == self.proc.pid)]

    def assert_nothing_left(self) -> None:
        deadline = time.monotonic() + GONE_TIMEOUT_S
        while (left := self.alive()) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, f"still running {GONE_TIMEOUT_S} s after gear ended:\n" + "\n".join(left)

    def log(self) -> str:
        return self.err.read_text(errors="replace")[-3000:]

    def cleanup(self) -> None:
        """Kills whatever is left (nothing, when the tests pass)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        for pid, start in self.recorded.items():  # an escapee of the session
            if (st := _stat(pid)) and st[3] == start and st[1] not in "ZX":
                os.kill(pid, signal.SIGKILL)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass


def scenario(*args: str, when: tuple[str, ...] = (), then=None):
    """A test's ``gear`` arguments (a data dir is added) and its deed, done once
    processes holding each of ``when`` run below gear."""
    def mark(test):
        test.gear_scenario = (list(args), when, then)
        return test
    return mark


@pytest.fixture(scope="module")
def launched(request, tmp_path_factory):
    """The ``gear`` processes of this module's selected tests, all started at once."""
    started = {}
    try:
        for item in request.session.items:
            spec = getattr(getattr(item, "function", None), "gear_scenario", None)
            if spec is not None and item.module.__name__ == __name__:
                args, when, then = spec
                tmp = tmp_path_factory.mktemp("gear")
                started[item.name] = Gear([*args, "--data-dir", str(tmp / "data")], tmp, when, then)
        yield started
    finally:
        for g in started.values():
            g.cleanup()


@pytest.fixture
def gear(launched, request) -> Gear:
    return launched[request.node.name]


def _kill_gear(g: Gear) -> None:
    os.kill(g.proc.pid, signal.SIGKILL)  # the gear process only, not its group


def _kill_cli(g: Gear) -> None:
    os.kill(g.cli(), signal.SIGKILL)


def _term_gear(g: Gear) -> None:
    os.kill(g.proc.pid, signal.SIGTERM)


@scenario(*TINY_RUN, when=(PREFECT_SERVER,), then=_kill_gear)
def test_sigkill_of_the_gear_pid_takes_the_prefect_server_down(gear):
    assert gear.returncode() == -signal.SIGKILL
    assert gear.seen(PREFECT_SERVER) and gear.seen("-m flows.cli")
    gear.assert_nothing_left()
    assert "the supervising process is gone" in gear.log()  # the CLI's own watch did it: nobody else was left


@scenario(*TINY_RUN, when=(PREFECT_SERVER,), then=_term_gear)
def test_sigterm_of_the_gear_pid_stops_the_run_and_everything_it_started(gear):
    code = gear.returncode()
    assert code == -signal.SIGTERM, (code, gear.log())  # forwarded: the CLI dies of it, and gear as it ($? 143)
    assert "run id:" not in gear.out.read_text()
    gear.assert_nothing_left()


@scenario(*TINY_RUN)
def test_a_normal_run_exits_0_prints_its_summary_and_leaves_nothing(gear):
    assert gear.returncode() == 0, gear.log()
    text = gear.out.read_text()
    for head in ("run id:", "MLflow run id:", "success from rho0:", "labels used:", "browse the run:"):
        assert any(line.startswith(head) for line in text.splitlines()), (head, text)
    assert "at 100 env steps)" in text and "95% interval" in text
    assert gear.seen(PREFECT_SERVER), "the run did not start Prefect's temporary server: nothing was tested"
    gear.assert_nothing_left()


SWEEP_RUNS = ("sweep-tiny-four_rooms-gcsl-s0", "sweep-tiny-four_rooms-gcsl-s1")


def _kill_cli_once_both_runs_collected(g: Gear) -> None:
    """SIGKILL of the CLI once each Dask worker's run has written its first shard: by
    then each worker has reported its flow and task runs to a Prefect API (the CLI's
    server, or one it started of its own, which the tree would show)."""
    data = Path(g.out).parent / "data" / "runs"
    deadline = time.monotonic() + END_TIMEOUT_S
    while not all(list((data / run / "trajectories").glob("shard-*.parquet")) for run in SWEEP_RUNS):
        if g.proc.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"the sweep's runs wrote no shard of each before gear ended or {END_TIMEOUT_S} s: "
                                 f"{g.log()}")
        g.record()
        time.sleep(0.1)
    g.record()
    _kill_cli(g)


@scenario("sweep", "--envs", "four_rooms", "--methods", "gcsl", "--seeds", "0", "1", "--steps", "200", "--name", "tiny",
          *TINY_RUN[7:], "--task-runner", "dask", "--dask-workers", "2", when=(PREFECT_SERVER, DASK_WORKER),
          then=_kill_cli_once_both_runs_collected)
def test_sigkill_of_the_cli_during_a_sweep_on_dask_ends_gear_like_it_and_leaves_nothing(gear):
    # the server and the workers, orphaned, went to gear (a subreaper), which killed them;
    # gear then dies of the signal its CLI died of: a shell's $? reads 128 + 9 = 137
    assert gear.returncode() == -signal.SIGKILL, gear.log()
    assert len(gear.seen(DASK_WORKER)) >= 2
    servers = gear.seen(PREFECT_SERVER)  # the workers report to the CLI's server, not one each of their own
    assert len(servers) == 1, [gear.commands[pid][:160] for pid in servers]
    gear.assert_nothing_left()


@scenario("run", "--steps", "0")
def test_an_argument_error_keeps_its_exit_code_and_message(gear):
    assert gear.returncode() == 2
    assert "the step budget must be a positive integer" in gear.log()
    gear.assert_nothing_left()


def test_a_helper_that_left_the_session_dies_when_the_command_ends_normally(tmp_path):
    """The subreaper at work, without gear: a helper double-forks into a session of its
    own (as a daemon, or ``mlflow server``, does) and the command exits 3; the helper
    dies with it, and the supervisor exits 3."""
    pid_file = tmp_path / "helper.pid"
    helper = (f"import os, time\nif os.fork() == 0:\n    os.setsid()\n    open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
              "    time.sleep(300)\n")
    command = ("import subprocess, sys, time\n"
               f"subprocess.run([sys.executable, '-c', {helper!r}])\n"
               f"while not __import__('os').path.exists({str(pid_file)!r}): time.sleep(0.01)\n"
               "sys.exit(3)\n")
    supervisor = ("import os, sys\nfrom infra.process_guard import supervise\n"
                  f"sys.exit(supervise([sys.executable, '-c', {command!r}], dict(os.environ), 'TOKEN'))\n")
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", supervisor], cwd=root, timeout=60, start_new_session=True)
    helper_pid = int(pid_file.read_text())
    try:
        assert proc.returncode == 3
        st = _stat(helper_pid)
        assert st is None or st[1] in "ZX", f"the helper {helper_pid} outlived the command: {_cmdline(helper_pid)}"
    finally:
        if (st := _stat(helper_pid)) and st[1] not in "ZX" and "time.sleep(300)" in _cmdline(helper_pid):
            os.kill(helper_pid, signal.SIGKILL)
