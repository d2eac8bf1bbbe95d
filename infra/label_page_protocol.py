"""uvicorn's HTTP/1.1 protocol (h11) with the connection rules the labelling page keeps.

Three additions to ``uvicorn.protocols.http.h11_impl.H11Protocol``, all about what a
slow, broken or hostile client can make a connection cost:

* a request head (request line and headers) must arrive within ``read_timeout_s`` of
  the connection opening, or the connection is closed unanswered; uvicorn alone waits
  for it forever. (The body's own deadline is the app's: it answers 408.)
* a head that h11 refuses is answered the app's way, as JSON naming what is accepted:
  h11 refuses Content-Length values that are not plain digits, longer than 20 digits
  or given twice with different values, which the app would answer 400 or 413 (see
  ``infra.label_page_app.declared_body_length``); uvicorn alone answers a bare
  "Invalid HTTP request received.".
* closing is graceful: when the client may still be sending (a refused body, say), the
  response is followed by a FIN and what still arrives is read and dropped for up to
  ``min(1, read_timeout_s)`` seconds. Closing a socket with unread bytes makes the
  kernel send a reset, which can destroy the response before the client reads it.

Writes of one event-loop step also go out as one ``send`` (see ConnectionTransport).
"""

from __future__ import annotations

import asyncio
import http
from typing import Callable

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from infra.label_page_app import HEADERS, MAX_BODY_BYTES, Refused, declared_body_length, refusal_body

_HEAD_LIMIT = 64 * 1024  # bytes of a request head kept to explain a refusal (h11 refuses heads over 16 KiB)


class ConnectionTransport:
    """The transport uvicorn writes a connection's response to, with two changes:

    * writes made in one event-loop step go out in one ``send`` (a response's head and
      body are written separately: two syscalls, and in a process with many busy
      threads every syscall of the event-loop thread may cost it a GIL hand-off);
    * ``close()`` lingers when the client may still be sending (``client_may_be_sending()``
      says so: a request body left unread): a FIN after the response, then what arrives
      is dropped until the client closes its side or ``linger_s`` passes. Otherwise it
      closes.
    """

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop, linger_s: float,
                 client_may_be_sending: Callable[[], bool]) -> None:
        self._transport = transport
        self._loop = loop
        self._linger_s = linger_s
        self._client_may_be_sending = client_may_be_sending
        self._pending: list[bytes] = []
        self._timer: asyncio.TimerHandle | None = None
        self.lingering = False

    def __getattr__(self, name: str):
        return getattr(self._transport, name)

    def write(self, data: bytes) -> None:
        if not data or self.is_closing():
            return
        if not self._pending:
            self._loop.call_soon(self._flush)
        self._pending.append(bytes(data))

    def _flush(self) -> None:
        if self._pending:
            data = b"".join(self._pending)
            self._pending.clear()
            if not self._transport.is_closing():
                self._transport.write(data)

    def is_closing(self) -> bool:
        return self.lingering or self._transport.is_closing()

    def close(self) -> None:
        if self.is_closing():
            return
        self._flush()
        if not self._client_may_be_sending() or not self._transport.can_write_eof():
            self._transport.close()
            return
        self.lingering = True
        self._transport.write_eof()
        self._transport.resume_reading()  # flow control may have paused it: keep reading, to drop
        self._timer = self._loop.call_later(self._linger_s, self._transport.close)

    def close_now(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._pending.clear()
        self._transport.close()


def refusal_of_head(head: bytes, limit: int) -> tuple[int, str]:
    """(status, message) for a request head h11 refused: the app's verdict on its
    Content-Length / Transfer-Encoding headers, or a plain 400."""
    lines = head.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]
    lengths, chunked = [], False
    for line in lines:
        name, sep, value = line.partition(b":")
        name = name.strip().lower()
        if sep and name == b"content-length":
            lengths.append(value.strip().decode("latin-1"))
        elif sep and name == b"transfer-encoding":
            chunked = True
    try:
        if lengths or chunked:
            declared_body_length(lengths, chunked, limit)
    except Refused as exc:
        return exc.status, str(exc)
    return 400, "the request is not valid HTTP/1.1; send GET or POST requests with well-formed headers"


class LabelPageProtocol(H11Protocol):
    """H11Protocol plus a head deadline, JSON refusals of bad heads and lingering closes
    (see the module docstring). Built by uvicorn with ``read_timeout_s`` and
    ``max_body_bytes`` bound (``functools.partial``)."""

    def __init__(self, *args, read_timeout_s: float, max_body_bytes: int = MAX_BODY_BYTES, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.read_timeout_s = read_timeout_s
        self.max_body_bytes = max_body_bytes
        self._head: bytearray | None = bytearray()  # the request head so far; None once parsed
        self._head_timer: asyncio.TimerHandle | None = None
        self._dropped = 0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(ConnectionTransport(  # type: ignore[arg-type]
            transport, self.loop, min(1.0, self.read_timeout_s), self._client_may_be_sending))
        self._head_timer = self.loop.call_later(self.read_timeout_s, self._head_too_slow)

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)
        self.transport.close_now()  # type: ignore[attr-defined]

    def data_received(self, data: bytes) -> None:
        if self.transport.lingering:  # type: ignore[attr-defined]
            self._dropped += len(data)
            if self._dropped > 4 * MAX_BODY_BYTES:
                self.transport.close_now()  # type: ignore[attr-defined]
            return
        if self._head is not None and len(self._head) < _HEAD_LIMIT:
            self._head += data[: _HEAD_LIMIT - len(self._head)]
        super().data_received(data)
        if self._head is not None and self.cycle is not None:  # h11 has parsed the head
            self._head = None
            self._cancel_head_timer()

    def _client_may_be_sending(self) -> bool:
        """True while a request body (or a refused head's) may still arrive unread."""
        return self.conn.their_state not in (h11.DONE, h11.MUST_CLOSE, h11.CLOSED) or bool(self.conn.trailing_data[0])

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_too_slow(self) -> None:
        self._head_timer = None
        if self.cycle is None:
            self.transport.close()

    def send_400_response(self, msg: str) -> None:
        """h11 refused the request head (uvicorn calls this then): answer in JSON, close."""
        self._cancel_head_timer()
        status, message = refusal_of_head(bytes(self._head or b""), self.max_body_bytes)
        body = refusal_body(message)
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        headers += [(k.lower().encode(), v.encode()) for k, v in HEADERS.items()]
        reason = http.HTTPStatus(status).phrase.encode()
        self.transport.write(self.conn.send(h11.Response(status_code=status, headers=headers, reason=reason)))
        self.transport.write(self.conn.send(h11.Data(data=body)))
        self.transport.write(self.conn.send(h11.EndOfMessage()))
        self.transport.close()

