"""The progress bar of ``gear run``, and Prefect's temporary server started early.

The bar is up before torch, Prefect or MLflow are imported (only ``rich`` is), and
Prefect and MLflow are imported while it is live, so their log handlers write through
the bar's console (a log line goes above the bar, never through it). It moves with the
collectors' env steps inside a round (``infra.progress`` events from the ``collect``
tasks of this process; with Dask workers, once a round), names what the round is doing,
and shows an ETA from the env steps per second of the rounds done so far (training and
evaluation included), once two rounds have finished.

Prefect's temporary API server (started when no ``PREFECT_API_URL`` is set) takes
seconds to come up; ``start_prefect_server_early`` starts it in a thread at once, so
that it comes up while the CLI imports and checks, instead of after."""

from __future__ import annotations

import contextvars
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


class EarlyServer:
    """Prefect's temporary server, being started in a thread; ``wait()`` before the flow."""

    def __init__(self) -> None:
        self.error: BaseException | None = None
        self.started = False
        # the caller's context (a test harness's temporary settings live in a context variable)
        self._thread = threading.Thread(target=contextvars.copy_context().run, args=(self._start,),
                                        name="gear-prefect-server", daemon=True)
        self._thread.start()

    def _start(self) -> None:
        try:
            from prefect.settings import get_current_settings

            settings = get_current_settings()
            if settings.api.url or not settings.server.ephemeral.enabled:
                return  # a server of the user's (or a test harness's), or none allowed
            from prefect.server.api.server import SubprocessASGIServer

            SubprocessASGIServer().start()  # the one Prefect's client starts: it finds it running
            self.started = True
        except BaseException as exc:  # re-raised by wait(), in the caller's thread
            self.error = exc

    def wait(self) -> None:
        self._thread.join()
        if self.error is not None:
            raise self.error


def start_prefect_server_early() -> EarlyServer:
    return EarlyServer()
