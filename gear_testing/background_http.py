"""A threaded HTTP server in a daemon thread, with start / stop / context manager: the
lifecycle of the local MTurk server (gear_testing.mturk_server)."""

from __future__ import annotations

import threading
from http.server import BaseHTTPRequestHandler, HTTPServer, ThreadingHTTPServer


class BackgroundHTTPServer:
    """Subclasses set ``handler`` and ``thread_name`` and put what their handler needs
    on the server object in ``configure``."""

    handler: type[BaseHTTPRequestHandler]
    thread_name = "http"
    not_started = "the server is not started; call start() first"
    # the listen backlog: socketserver's default of 5 drops or resets a burst of clients
    # connecting at once (the kernel caps it at net.core.somaxconn)
    request_queue_size = 1024
    server_class: type[HTTPServer] = ThreadingHTTPServer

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
