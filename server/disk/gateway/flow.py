"""Flow control between the gateway and a client that reads its stream slowly, or not at all.

Two pieces, each bounding what one such client costs:

- The engine side (``stream_buffer_steps``, :mod:`disk.orchestration.batching`): a rollout runs at
  most that many steps ahead of what its stream has taken, then pauses. Without it a client that
  never reads made the gateway buffer every step of its rollout: 4 clients with small receive
  buffers took the gateway from 0.51 to 4.17 GB (issue 29).
- The connection side (:class:`SendTimeout`, ``send_timeout_s``): uvicorn waits for the socket to
  drain before it writes the next part of a response, so a client that takes nothing holds its
  rollout slot for as long as it stays connected (those 4 clients held all 4 slots for 200 s, and
  everyone else got 429). A response whose client takes none of its bytes for ``send_timeout_s`` is
  ended here: the connection is closed, the stream's rollout cancelled and its slot freed, and the
  stall counted (``disk_gateway_errors_total{kind="stalled"}``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from ..logs import get_logger

log = get_logger("disk.gateway.flow")


class StalledClient(Exception):
    """The client took no bytes of its response within ``send_timeout_s``."""


class SendTimeout:
    """ASGI middleware: each part of an HTTP response body must be taken by the client (written to
    its socket) within ``timeout_s`` seconds, or the response ends there (``on_stall`` is called
    once per such response). The wait is uvicorn's own: it waits for the socket to drain before it
    writes, so the time counts only while the client's socket is full."""

    def __init__(self, app: Any, timeout_s: float, on_stall: Callable[[], None] = lambda: None) -> None:
        self.app, self.timeout_s, self.on_stall = app, float(timeout_s), on_stall

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        stalled = False

        async def timed_send(message: dict) -> None:
            nonlocal stalled
            if stalled:  # another task of the response (an SSE ping) after the stall
                raise StalledClient("the response already stalled")
            if message["type"] != "http.response.body":
                await send(message)
                return
            try:
                await asyncio.wait_for(send(message), self.timeout_s)
            except asyncio.TimeoutError:
                stalled = True
                self.on_stall()
                log.warning(
                    "client took no bytes of its response: closed",
                    path=scope.get("path"),
                    client=(scope.get("client") or ("?",))[0],
                    send_timeout_s=self.timeout_s,
                )
                raise StalledClient(f"no bytes taken within {self.timeout_s:g} s (send_timeout_s)") from None

        try:
            await self.app(scope, receive, timed_send)
        except BaseException:
            if not stalled:
                raise
            # the response ends unfinished: the server closes the connection (a client cannot be
            # told anything more through a socket it does not read)
