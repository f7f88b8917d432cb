"""The gateway's driving sessions: WebSocket ``/v1/drive`` handed to :class:`DriveServing` (kept on
``app.state.drive``). A closed-loop client opens (or attaches to) a session, then sends one plan per
rollout step and gets the step's frame back (:mod:`disk_client.protocol`, the drive messages).

- One message at a time per connection, each a JSON text frame answered by one JSON text frame;
  a refused message is answered with an ``error`` (its ``status`` as HTTP would say it) and the
  connection stays open, except for a wrong API key (401) or a full gateway (429), after which the
  gateway closes it (code 1008 or 1013).
- The session's state lives in a drive store (:mod:`disk.drive_store`) where the backend's engine
  runs (the embedded backend's, or the Triton server's): the connection holds its lease, renewed
  with every step and while it idles; a disconnect leaves the session to its TTL, and any
  connection (of the same API key) may attach to it then.
- The engine work runs where the rollouts' does (the embedded backend's batcher, or Triton's
  ``disk_drive`` over the branch models): concurrent sessions' steps share each diffusion step's
  network call.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid

from fastapi import WebSocket, WebSocketDisconnect

from disk_client.errors import MAX_ERROR_CHARS
from disk_client.protocol import DRIVE_MESSAGES, DriveAttach, DriveClose, DriveError, DriveEvent, DriveOpen, DriveStep

from ..drive_rules import Stepped, parse_message, refusal_of
from ..drive_store import SessionRefused
from ..sessions import SessionsUnavailable
from ..settings import Settings
from .backends import Backend, BackendFailure, BackendUnavailable
from .metrics import GatewayMetrics
from .rollouts import decode_context, dumps, png_b64

log = logging.getLogger("disk.gateway")


class Answer(Exception):
    """A message refused: the ``error`` answer's status, kind and message."""

    def __init__(self, status: int, kind: str, message: str) -> None:
        super().__init__(message)
        self.status, self.kind = status, kind


class DriveServing:
    """What ``/v1/drive`` runs (one per app)."""

    def __init__(self, backend: Backend, settings: Settings, metrics: GatewayMetrics, tenant, limits) -> None:
        self.backend, self.settings, self.metrics = backend, settings, metrics
        self.tenant = tenant  # the caller's tenant from its headers (RolloutServing.tenant)
        self.limits = limits  # the request models' validation context (the server's own limits)
        self.image_size, self.context_frames = limits["image_size"], limits["context_frames"]
        self.connections = 0

    async def send(self, ws: WebSocket, model) -> None:
        await ws.send_text(dumps(model.model_dump(mode="json", exclude_none=True)))

    async def refuse(self, ws: WebSocket, status: int, kind: str, message: str) -> None:
        self.metrics.errors.labels(kind=kind).inc()
        await self.send(ws, DriveError(status=status, error={"kind": kind, "message": message[:MAX_ERROR_CHARS]}))

    async def __call__(self, ws: WebSocket) -> None:
        tenant = self.tenant(ws)
        await ws.accept()
        if tenant is None:
            await self.refuse(
                ws, 401, "unauthorized", "missing or wrong API key (Authorization: Bearer KEY or X-API-Key)"
            )
            await ws.close(code=1008)
            return
        if self.backend.drive_problem is not None:
            await self.refuse(ws, 501, "unsupported", f"driving: {self.backend.drive_problem}")
            await ws.close(code=1011)
            return
        if self.connections >= self.settings.max_drive_connections:
            await self.refuse(
                ws,
                429,
                "busy",
                f"{self.connections} driving connections open (max_drive_connections "
                f"{self.settings.max_drive_connections})",
            )
            await ws.close(code=1013)
            return
        self.connections += 1
        self.metrics.drive_connections.inc()
        conn = Connection(self, ws, self.backend.drive_session(uuid.uuid4().hex, tenant))
        try:
            await conn.serve()
        finally:
            self.connections -= 1
            self.metrics.drive_connections.dec()


class Connection:
    """One client's connection: at most one session held at a time (``session``, the backend's)."""

    def __init__(self, serving: DriveServing, ws: WebSocket, session) -> None:
        self.serving, self.ws, self.session = serving, ws, session
        self.renewer: asyncio.Task | None = None

    async def serve(self) -> None:
        s = self.serving
        try:
            while True:
                msg = await self.ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                kind = "message"
                try:
                    text = msg.get("text")
                    if text is None:
                        raise Answer(400, "invalid", "message: JSON text frames only (got a binary frame)")
                    if len(text) > s.settings.max_body_bytes:  # uvicorn's ws_max_size closes larger ones first (1009)
                        raise Answer(
                            413, "too_large", f"message: must be <= {s.settings.max_body_bytes} bytes (max_body_bytes)"
                        )
                    parsed = await asyncio.to_thread(self.parse, text)
                    kind = parsed.type
                    answer = await self.handle(parsed)
                    s.metrics.drive_messages.labels(type=kind, outcome="ok").inc()
                    await s.send(self.ws, answer)
                except Answer as e:
                    if kind in DRIVE_MESSAGES:
                        s.metrics.drive_messages.labels(type=kind, outcome="refused").inc()
                    await s.refuse(self.ws, e.status, e.kind, str(e))
                self.held(self.session.drive is not None)
        except WebSocketDisconnect:
            return
        finally:
            self.held(False)
            await self.session.leave()

    def parse(self, text: str):
        """The message as its model, or Answer 400 / 422 naming the fields."""
        try:
            return parse_message(text, self.serving.limits)
        except SessionRefused as e:
            raise Answer(e.status, e.kind, str(e)) from None

    async def handle(self, msg):
        s, session = self.serving, self.session
        try:
            if isinstance(msg, DriveOpen):
                frames, poses = await asyncio.to_thread(decode_context, msg, s.image_size, s.context_frames)
                return await session.open(msg, frames, poses)
            if isinstance(msg, DriveAttach):
                return await session.attach(msg.session_id)
            if isinstance(msg, DriveStep):
                return await self.step(msg)
            assert isinstance(msg, DriveClose)
            return await session.close()
        except BackendUnavailable as e:
            raise Answer(503, "unavailable", str(e)) from None
        except BackendFailure as e:
            raise Answer(502, "backend", str(e)) from None
        except Exception as e:
            refused = refusal_of(e)
            if refused is None:
                raise
            raise Answer(refused.status, refused.kind, str(refused)) from None

    async def step(self, msg: DriveStep) -> DriveEvent:
        t0 = time.perf_counter()
        s = self.serving
        out = await self.session.step(msg.plan)
        event = await asyncio.to_thread(self.event, out)
        s.metrics.observe_step(event, out.policy)
        s.metrics.drive_step.observe(time.perf_counter() - t0)
        return event

    @staticmethod
    def event(out: Stepped) -> DriveEvent:
        """The step's answer: its typed event with the frame as base64 PNG and TrajDiT's prediction,
        where it ran, as lists (a copy; the session's event is left as it is)."""
        trajectory = None if out.trajectory is None else out.trajectory.tolist()
        return out.event.model_copy(update={"frames": [png_b64(f) for f in out.frames], "trajectory": trajectory})

    def held(self, now: bool) -> None:
        """Count the session held, and keep its lease while the connection idles."""
        if now and self.renewer is None:
            self.serving.metrics.drive_sessions.inc()
            self.renewer = asyncio.create_task(self.renew())
        elif not now and self.renewer is not None:
            self.serving.metrics.drive_sessions.dec()
            self.renewer.cancel()
            self.renewer = None

    async def renew(self) -> None:
        every = self.serving.settings.drive_lease_s / 3
        while True:
            await asyncio.sleep(every)
            try:
                await self.session.renew()
            except SessionRefused:  # expired or taken: the next step says so
                return
            except SessionsUnavailable:
                continue
