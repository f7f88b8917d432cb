"""Connection limits for the gateway's HTTP/1.1 server (``disk serve``): what a client may cost before
it has sent a whole request, and so before it is authenticated.

uvicorn as ``disk serve`` ran it had none of these (issue 29). On loopback about 19,990 half-open
connections used up the process's file descriptors, and ``/healthz`` stopped answering; a connection
that sent nothing was held for as long as its client liked (100 s and more); and one 200 MB header
line was read whole, answered 200 and cost about its size in resident memory. The limits here are
the ones nginx and Envoy have by default, with our settings' values:

- ``header_timeout_s`` (nginx ``client_header_timeout``): the request line and headers must arrive
  within this many seconds, counted from the connection's opening for its first request and from
  the first byte of each later one. Past it the client gets 408 and the connection is closed.
- ``max_header_bytes`` (nginx ``large_client_header_buffers``, Envoy ``max_request_headers_kb``): a
  request line and headers longer than this are answered 431 as soon as the limit is crossed: h11
  holds at most the limit plus one socket read (about 256 kB) of an unfinished head, and what
  the client sends after the answer is read and dropped, never kept.
- ``max_connections`` (nginx ``worker_connections``, Envoy's connection limit): a connection
  accepted while this many are open is answered 503 at once and closed, so the process keeps file
  descriptors for the clients it already has, and ``/healthz`` on those keeps answering. uvicorn's
  own ``limit_concurrency`` does not do this: it counts requests in flight as well as connections,
  and answers 503 only to a request, so idle connections still pile up.
- ``keep_alive_s``: an idle keep-alive connection is closed this long after its last response
  (uvicorn's ``timeout_keep_alive``).

Each error is answered with the gateway's JSON error body, naming the setting and its limit. After
answering, the connection sends its FIN at once but reads and drops what the client still sends for
up to :data:`LINGER_S` seconds before it closes (nginx's lingering close): closing a socket with
unread input makes the kernel reset the connection, and a client still sending its oversized header
could then lose the answer. Connections rejected by ``max_connections`` are closed without that
wait, since they are the ones that must not hold a descriptor.

Measured on loopback (2 shared cores, the analytic model): a 200 MB header line was answered 200
after 96 s with the process's RSS up 202 MiB (264 to 466); now it is answered 431 in 0.4 s with RSS
up 1 MiB. A connection that sends nothing is answered 408 after ``header_timeout_s`` (10.0 s). With
5000 idle connections opened against the default cap of 1000, ``/healthz`` on a connection opened
before them answered in 9 ms, a new connection got 503, and once they closed new ones were served.
The price of uvicorn's h11 protocol instead of httptools: ``/healthz`` on one keep-alive connection
at 153 to 201 requests/s against 204 to 257 (three runs each, on a loaded machine); rollouts showed
no difference within the noise.

The cap only protects the process if it can hold that many descriptors: ``disk serve`` raises its
soft ``RLIMIT_NOFILE`` to ``max_connections`` plus :data:`SPARE_DESCRIPTORS` where the hard limit
allows, and warns where it does not (a common default soft limit is 1024, below 1000 connections
plus what torch, the logs and the session store hold).
"""

from __future__ import annotations

import asyncio
import json
import resource
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, ClassVar

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from ..logs import get_logger
from ..settings import Settings

log = get_logger("disk.gateway.connections")

# seconds a connection answered with an error goes on reading and dropping its client's input
LINGER_S = 2.0
# a malformed request's h11 diagnostic is quoted in the answer up to this many characters
MAX_DETAIL_CHARS = 200
# file descriptors the process needs besides its connections (listening socket, event loop, logs,
# libraries, the session store, backend channels)
SPARE_DESCRIPTORS = 256


@dataclass(frozen=True)
class ConnectionLimits:
    header_timeout_s: float
    max_header_bytes: int
    max_connections: int
    keep_alive_s: float

    @classmethod
    def from_settings(cls, settings: Settings) -> ConnectionLimits:
        return cls(
            header_timeout_s=settings.header_timeout_s,
            max_header_bytes=settings.max_header_bytes,
            max_connections=settings.max_connections,
            keep_alive_s=settings.keep_alive_s,
        )


def error_response(status: int, kind: str, message: str, headers: tuple[tuple[str, str], ...] = ()) -> bytes:
    """A whole HTTP/1.1 answer with the gateway's JSON error body that closes its connection."""
    body = json.dumps({"error": {"kind": kind, "message": message}}).encode()
    lines = [
        f"HTTP/1.1 {status} {HTTPStatus(status).phrase}",
        "content-type: application/json",
        f"content-length: {len(body)}",
        "connection: close",
        *(f"{name}: {value}" for name, value in headers),
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("ascii") + body


def head_bytes(request: h11.Request) -> int:
    """About how many bytes a parsed request line and headers took on the wire."""
    line = len(request.method) + len(request.target) + len(b"  HTTP/1.1\r\n")
    return line + sum(len(name) + len(value) + 4 for name, value in request.headers.raw_items()) + 2


class HeadLimitedConnection(h11.Connection):
    """An h11 server connection that refuses a request head over ``max_header_bytes`` whether it came
    in many reads (h11's own ``max_incomplete_event_size``) or in one, and that keeps the last error
    so the answer can tell a head too large (431) from a malformed one (400)."""

    def __init__(self, max_header_bytes: int) -> None:
        super().__init__(h11.SERVER, max_incomplete_event_size=max_header_bytes)
        self.max_header_bytes = max_header_bytes
        self.error: h11.RemoteProtocolError | None = None

    def next_event(self) -> Any:
        try:
            event = super().next_event()
            if isinstance(event, h11.Request) and head_bytes(event) > self.max_header_bytes:
                raise h11.RemoteProtocolError("request head too large", error_status_hint=431)
            return event
        except h11.RemoteProtocolError as exc:
            self.error = exc
            raise


class LimitedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the limits of :class:`ConnectionLimits` (a subclass per set of
    limits, from :func:`limited_protocol`, since uvicorn builds its protocols from a class)."""

    limits: ClassVar[ConnectionLimits]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.head = HeadLimitedConnection(self.limits.max_header_bytes)
        self.conn = self.head
        # uvicorn types it int; it is handed to call_later, which takes any number of seconds
        self.timeout_keep_alive = self.limits.keep_alive_s  # type: ignore[assignment]
        self.header_timer: asyncio.TimerHandle | None = None
        self.linger_timer: asyncio.TimerHandle | None = None
        self.admitted = False  # counted among the server's connections
        self.answered = False  # answered with an error: input is dropped until the connection closes

    # -- connections

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        n = self.limits.max_connections
        if len(self.server_state.connections) >= n:
            self.transport, self.answered = transport, True
            message = f"the gateway has max_connections={n} connections open; retry later"
            transport.write(error_response(503, "too_many_connections", message, (("retry-after", "1"),)))
            transport.close()
            return
        self.admitted = True
        super().connection_made(transport)
        self.start_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        for timer in (self.header_timer, self.linger_timer):
            if timer is not None:
                timer.cancel()
        self.header_timer = self.linger_timer = None
        if self.admitted:
            super().connection_lost(exc)

    def shutdown(self) -> None:
        if self.answered:
            self.transport.close()
        else:
            super().shutdown()

    # -- the request head: its time and its size

    def start_header_timer(self) -> None:
        self.header_timer = self.loop.call_later(self.limits.header_timeout_s, self.header_timeout)

    def header_timeout(self) -> None:
        self.header_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            t = self.limits.header_timeout_s
            self.answer(
                408, "header_timeout", f"the request line and headers did not arrive within header_timeout_s={t:g} s"
            )

    def data_received(self, data: bytes) -> None:
        if self.answered:
            return
        if self.header_timer is None and self.conn.their_state is h11.IDLE:
            self.start_header_timer()  # the first byte of a keep-alive connection's next request
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self.header_timer is not None and self.conn.their_state is not h11.IDLE:
            self.header_timer.cancel()  # the head is in (or the request failed)
            self.header_timer = None

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to a request h11 refused: here 431 for a head over the limit, else 400."""
        error = self.head.error
        if error is not None and error.error_status_hint == 431:
            n = self.limits.max_header_bytes
            self.answer(431, "headers_too_large", f"the request line and headers are over max_header_bytes={n} bytes")
        else:
            detail = str(error or msg)[:MAX_DETAIL_CHARS]
            self.answer(400, "bad_request", f"malformed HTTP/1.1 request: {detail}")

    # -- answering with an error

    def answer(self, status: int, kind: str, message: str) -> None:
        """Answer with the JSON error body, send FIN, then drop input until the client closes or
        :data:`LINGER_S` passes."""
        if self.answered or self.transport.is_closing():
            return
        self.answered = True
        self._unset_keepalive_if_required()
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None
        self.transport.write(error_response(status, kind, message))
        if not self.transport.can_write_eof():
            self.transport.close()
            return
        self.transport.write_eof()
        self.transport.resume_reading()  # reading may be paused (flow control): drain, to drop
        self.linger_timer = self.loop.call_later(LINGER_S, self.transport.close)


def limited_protocol(limits: ConnectionLimits) -> type[LimitedH11Protocol]:
    """The protocol class uvicorn's ``http`` option takes, bound to ``limits``."""

    class GatewayH11Protocol(LimitedH11Protocol):
        pass

    GatewayH11Protocol.limits = limits
    return GatewayH11Protocol


def ensure_descriptors(max_connections: int) -> int:
    """Raise the soft limit on open files to ``max_connections`` + :data:`SPARE_DESCRIPTORS` where
    the hard limit allows (warning where it does not); the soft limit it leaves."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = max_connections + SPARE_DESCRIPTORS
    if soft != resource.RLIM_INFINITY and soft < want:
        raised = want if hard == resource.RLIM_INFINITY else min(want, hard)
        if raised > soft:
            resource.setrlimit(resource.RLIMIT_NOFILE, (raised, hard))
            soft = raised
        if soft < want:
            log.warning(
                "max_connections needs more open files than the process may have",
                max_connections=max_connections,
                open_files_limit=soft,
                needed=want,
            )
    return soft
