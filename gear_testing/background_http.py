"""A threaded HTTP server in a daemon thread, with start / stop / context manager:
the lifecycle the labelling page and the local MTurk server share.

``PooledHTTPServer`` serves each connection on a pool of worker threads that grows with
the load (and shrinks when idle) instead of starting a thread per connection: starting
a thread makes the accepting thread wait for the new one to run, which under a burst
of connections (and a busy GIL) serialises the accept loop into seconds of queueing.
"""

from __future__ import annotations

import queue
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer, ThreadingHTTPServer


class PooledHTTPServer(HTTPServer):
    """An HTTPServer whose connections are handled by worker threads taken from a pool:
    a worker is added when more connections wait than workers are idle (up to
    ``max_workers``; beyond that connections wait in the queue), and leaves after
    ``idle_exit_s`` without work. Workers are daemon threads."""

    max_workers = 1024
    idle_exit_s = 30.0

    def __init__(self, *args, **kwargs) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._pool_lock = threading.Lock()
        self._idle = 0
        self._workers = 0
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address) -> None:
        self._jobs.put((request, client_address))
        with self._pool_lock:
            grow = self._jobs.qsize() > self._idle and self._workers < self.max_workers
            if grow:
                self._workers += 1
        if grow:
            threading.Thread(target=self._work, name="http-worker", daemon=True).start()

    def _work(self) -> None:
        while True:
            with self._pool_lock:
                self._idle += 1
            try:
                job = self._jobs.get(timeout=self.idle_exit_s)
            except queue.Empty:
                job = None
            with self._pool_lock:
                self._idle -= 1
                if job is None:  # idle too long, or server_close
                    self._workers -= 1
                    return
            request, client_address = job
            try:
                self.finish_request(request, client_address)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                self.shutdown_request(request)

    def server_close(self) -> None:
        super().server_close()
        with self._pool_lock:
            workers = self._workers
        for _ in range(workers):
            self._jobs.put(None)


class BackgroundHTTPServer:
    """Subclasses set ``handler`` and ``thread_name`` and put what their handler needs
    on the server object in ``configure``."""

    handler: type[BaseHTTPRequestHandler]
    thread_name = "http"
    not_started = "the server is not started; call start() first"
    # the listen backlog: socketserver's default of 5 drops or resets a burst of clients
    # connecting at once (the kernel caps it at net.core.somaxconn)
    request_queue_size = 1024
    server_class: type[HTTPServer] = ThreadingHTTPServer  # or PooledHTTPServer

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._httpd: HTTPServer | None = None
        self._thread: threading.Thread | None = None

    def configure(self, httpd: HTTPServer) -> None:
        """Attach the state the handler reads from ``self.server``."""

    @property
    def url(self) -> str:
        if self._httpd is None:
            raise RuntimeError(self.not_started)
        return f"http://{self.host}:{self._httpd.server_address[1]}"

    def start(self):
        httpd = self.server_class((self.host, self.port), self.handler, bind_and_activate=False)
        httpd.daemon_threads = True  # ThreadingHTTPServer: a thread per connection, not joined on close
        httpd.request_queue_size = self.request_queue_size  # read by listen() in server_activate
        try:
            httpd.server_bind()
            httpd.server_activate()
        except BaseException:
            httpd.server_close()
            raise
        self.configure(httpd)
        self._httpd = httpd
        self._thread = threading.Thread(target=httpd.serve_forever, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._thread.join(timeout=5)
            self._httpd = None

    def __enter__(self):
        return self.start() if self._httpd is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
