"""The progress bar of ``gear run``, and Prefect's temporary server started early.

The bar is up before torch, Prefect or MLflow are imported (only ``rich`` is), and
Prefect and MLflow are imported while it is live, so their log handlers write through
the bar's console (a log line goes above the bar, never through it). It moves with the
collectors' env steps inside a round (``infra.progress`` events from the ``collect``
tasks of this process; with Dask workers, once a round), names what the round is doing,
and shows an ETA from the env steps per second of the rounds done so far (training and
evaluation included), once two rounds have finished.

Prefect's temporary API server (started when no ``PREFECT_API_URL`` is configured) takes
seconds to come up; ``start_prefect_server_early`` spawns it before Prefect is even
imported, so that it comes up on the other core while the CLI imports and checks,
instead of after (``EarlyServer``)."""

from __future__ import annotations

import threading
import time

from rich.console import Console
from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
from rich.text import Text

from infra import progress as events


def _clock(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class EtaColumn(ProgressColumn):
    """``ETA m:ss`` counted down from the last estimate (``task.fields['eta_end']``)."""

    def render(self, task) -> Text:
        end = task.fields.get("eta_end")
        if task.finished:
            return Text("done", style="green")
        return Text("ETA " + (_clock(end - time.monotonic()) if end else "-:--"), style="cyan")


class RunProgress:
    """The bar of one ``gear run``: a context manager listening to ``infra.progress``."""

    def __init__(self, description: str, total_steps: int, console: Console | None = None) -> None:
        self.total = int(total_steps)
        self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(bar_width=20),
                            TextColumn("{task.fields[status]}"),
                            EtaColumn(), TimeElapsedColumn(), console=console or Console(stderr=True),
                            transient=False, refresh_per_second=4)
        self.task = self.bar.add_task(description, total=self.total, status="starting", eta_end=None)
        self._lock = threading.Lock()
        self._round_steps: dict[tuple[int, int], int] = {}
        self._phase = ""
        self._success = float("nan")
        self._labels = 0
        self._marks: list[tuple[float, int]] = []  # (time, env steps) at each finished round

    def __enter__(self) -> "RunProgress":
        self.bar.start()
        events.add_listener(self.on_event)
        return self

    def __exit__(self, exc_type, *exc) -> None:
        events.remove_listener(self.on_event)
        if exc_type is not None:  # the error's one line is all that stays on the screen
            self.bar.live.transient = True
            if not self.bar.console.is_terminal:
                self.bar.console.quiet = True
        self.bar.stop()

    def status(self, text: str) -> None:
        self.bar.update(self.task, status=text)

    def _line(self, steps: int) -> str:
        success = "-" if self._success != self._success else f"{self._success:.2f}"
        return f"{self._phase:<17s} {steps}/{self.total} steps  success {success}  {self._labels} labels"

    def on_event(self, ev: events.ProgressEvent) -> None:
        with self._lock:
            if ev.kind == "steps":
                self._round_steps[(ev.round_index, ev.collector)] = int(ev.env_steps)
                steps = int(ev.round_base_steps) + sum(v for (r, _), v in self._round_steps.items()
                                                       if r == ev.round_index)
                self.bar.update(self.task, completed=steps, status=self._line(steps))
            elif ev.kind == "phase":
                self._phase = f"round {ev.round_index} {ev.phase}"
                self.bar.update(self.task, status=self._line(int(self.bar.tasks[0].completed)))
            elif ev.kind == "round":
                m = ev.metrics
                if "eval_success_rate" in m:
                    self._success = float(m["eval_success_rate"])
                self._labels = int(m.get("labels_total", self._labels))
                steps = int(m.get("env_steps", 0))
                self._round_steps = {k: v for k, v in self._round_steps.items() if k[0] > ev.round_index}
                now = time.monotonic()
                self._marks.append((now, steps))
                eta_end = None
                if len(self._marks) >= 2 and steps > self._marks[0][1]:
                    rate = (steps - self._marks[0][1]) / (now - self._marks[0][0])
                    eta_end = now + max(0, self.total - steps) / rate
                self._phase = f"round {ev.round_index} done"
                self.bar.update(self.task, completed=steps, status=self._line(steps), eta_end=eta_end)


def prefect_home():
    """Prefect's home folder (``$PREFECT_HOME``, else ``~/.prefect``), read without importing Prefect."""
    import os
    from pathlib import Path

    return Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser()


def user_api_url() -> str | None:
    """A Prefect API URL the user configured, read without importing Prefect: the
    environment, the active profile (``$PREFECT_PROFILES_PATH`` or
    ``$PREFECT_HOME/profiles.toml``), ``prefect.toml`` / ``pyproject.toml`` /
    ``.env`` in the working folder. Any of these keeps gear off its own server."""
    import os
    import tomllib
    from pathlib import Path

    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    profiles = Path(os.environ.get("PREFECT_PROFILES_PATH") or prefect_home() / "profiles.toml").expanduser()
    try:
        data = tomllib.loads(profiles.read_text())
        active = os.environ.get("PREFECT_PROFILE") or data.get("active", "ephemeral")
        url = data.get("profiles", {}).get(active, {}).get("PREFECT_API_URL")
        if url:
            return url
    except (OSError, ValueError):
        pass
    for name, table in (("prefect.toml", ()), ("pyproject.toml", ("tool", "prefect"))):
        try:
            data = tomllib.loads(Path(name).read_text())
        except (OSError, ValueError):
            continue
        for key in table:
            data = data.get(key, {})
        if isinstance(data.get("api"), dict) and data["api"].get("url"):
            return data["api"]["url"]
    try:
        for line in Path(".env").read_text().splitlines():
            if line.strip().startswith("PREFECT_API_URL="):
                return line.split("=", 1)[1].strip().strip("'\"") or None
    except OSError:
        pass
    return None


class EarlyServer:
    """Prefect's temporary API server, started before Prefect is imported.

    In a fresh ``gear`` process (Prefect not imported yet, no API URL configured) the
    server is spawned at once as a subprocess (the command Prefect's own temporary
    server runs), so that it comes up on the other core while this process imports
    torch, Prefect and MLflow; ``PREFECT_API_URL`` then points everything (this process,
    Dask workers) at it, and it is stopped at exit. Where Prefect is imported already
    (a Python caller, the tests' harness) nothing is started here: Prefect's settings
    are already read, and Prefect starts its own server when the flow needs one."""

    def __init__(self) -> None:
        import os
        import sys

        self.process = None
        self.url: str | None = None
        self._start_lock = None  # held from the spawn until the server answers (``wait``)
        allowed = os.environ.get("PREFECT_SERVER_ALLOW_EPHEMERAL_MODE", "").lower() not in ("0", "false")
        if "prefect" not in sys.modules and allowed and user_api_url() is None:
            self._spawn()

    def _spawn(self) -> None:
        import atexit
        import importlib.util
        import os
        import socket
        import subprocess
        import sys
        from pathlib import Path

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        package = Path(importlib.util.find_spec("prefect").origin).parent
        # Several ``gear`` processes starting at once on one Prefect home (a sweep's jobs, a
        # bench running two runs) would each create and migrate the same SQLite database, and
        # all but one server would die on "table ... already exists". Whoever holds this lock
        # starts its server alone; the lock is let go once that server answers (``wait``).
        self._start_lock = _lock_server_start(prefect_home())
        env = dict(os.environ, PREFECT_UI_ENABLED="0", PREFECT__SERVER_EPHEMERAL="1", PREFECT__SERVER_FINAL="1")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--app-dir", str(package.parent), "--factory",
             "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(port),
             "--log-level", "error", "--lifespan", "on"], env=env, stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL)  # its errors still reach stderr
        atexit.register(self.stop)
        self.url = f"http://127.0.0.1:{port}/api"
        os.environ["PREFECT_API_URL"] = self.url  # read by Prefect when it is imported, inherited by workers

    def wait(self, timeout_s: float | None = None) -> None:
        """Until the spawned server answers; raises if it ended or did not answer in time."""
        if self.process is None:
            return
        try:
            self._wait_until_answered(timeout_s)
        finally:
            self._release_start_lock()

    def _wait_until_answered(self, timeout_s: float | None) -> None:
        import os
        import urllib.request

        limit = timeout_s or float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120"))
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"Prefect's temporary server ended with exit code {self.process.returncode} "
                                   "before it answered")
            try:
                with urllib.request.urlopen(f"{self.url}/health", timeout=2) as response:
                    if response.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"Prefect's temporary server did not answer within {limit:.0f} s "
                           "(PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS)")

    def _release_start_lock(self) -> None:
        lock, self._start_lock = self._start_lock, None
        if lock is not None:
            lock.close()  # closing the file lets go of its flock

    def stop(self) -> None:
        import os

        self._release_start_lock()
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except Exception:
                self.process.kill()
        if self.url and os.environ.get("PREFECT_API_URL") == self.url:
            del os.environ["PREFECT_API_URL"]


def _lock_server_start(home):
    """An exclusive ``flock`` on ``<prefect home>/gear-server-start.lock``, waited for; the
    open file is returned (closing it lets go). ``None`` where the home cannot be written."""
    import fcntl

    try:
        home.mkdir(parents=True, exist_ok=True)
        handle = open(home / "gear-server-start.lock", "a")
    except OSError:
        return None  # a read-only home: Prefect itself will say what is wrong
    fcntl.flock(handle, fcntl.LOCK_EX)
    return handle


def start_prefect_server_early() -> EarlyServer:
    return EarlyServer()
