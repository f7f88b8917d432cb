"""The gateway's rollouts: ``POST /v1/rollouts`` handed to :class:`RolloutServing` (kept on
``app.state.rollouts``), which checks the request (key, media type, size, the strict request model of
:mod:`disk_client.protocol`, validated off the event loop), takes one of ``max_concurrency`` slots,
decodes the client's context, starts the backend's stream and answers with Server-Sent Events
(``sse-starlette``: an ``id:`` per step, keep-alive pings), NDJSON or one JSON document. The slot
is released in one place, :meth:`Slot.release`, by whoever holds it last (the handler, or the stream
it hands it to). A client that disconnects cancels its rollout in the backend."""

from __future__ import annotations

import asyncio
import base64
import hmac
import io
import json
import logging
import math
import threading
import time
from collections.abc import AsyncGenerator, Sequence

import numpy as np
from fastapi import Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import ValidationError
from sse_starlette.sse import EventSourceResponse, ServerSentEvent
from starlette.requests import ClientDisconnect

from disk_client.errors import MAX_ERROR_CHARS, describe_validation_error
from disk_client.protocol import (
    NDJSON,
    DriveOpen,
    ErrorEvent,
    Policy,
    RolloutBody,
    RolloutResult,
    StepEvent,
    json_value_bound,
    summarize,
)
from disk_client.step import Step

from ..service_rules import Cancelled, InvalidRequest
from ..sessions import SessionsUnavailable
from ..settings import Settings, key_digest
from .backends import Backend, BackendFailure, BackendUnavailable
from .metrics import GatewayMetrics

log = logging.getLogger("disk.gateway")


def dumps(doc) -> str:
    """JSON out: never NaN or Infinity (not JSON); a value that is not finite raises ValueError."""
    return json.dumps(doc, allow_nan=False)


def png_b64(frame: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def decode_frame(s: str, where: str, image_size) -> np.ndarray:
    """One base64 PNG context frame as uint8 [H, W, 3]. Only PNG is accepted (its signature is
    checked), and the size its header declares must be the model's frame size before anything is
    decompressed: a small file claiming a huge image is refused unread, and no more than H x W
    pixels are ever decoded."""
    import binascii

    from PIL import Image

    h, w = image_size
    try:
        data = base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError) as e:
        raise InvalidRequest(f"{where}: not a base64 PNG (not valid base64)") from e
    if not data.startswith(PNG_SIGNATURE):
        kind = next(
            (
                k
                for sig, k in ((b"\xff\xd8\xff", "JPEG"), (b"GIF8", "GIF"), (b"BM", "BMP"), (b"RIFF", "RIFF/WebP"))
                if data.startswith(sig)
            ),
            "not an image",
        )
        raise InvalidRequest(f"{where}: not a base64 PNG ({kind}; only PNG is accepted)")
    # the IHDR chunk comes first: length 13, type, width, height (big-endian)
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise InvalidRequest(f"{where}: not a base64 PNG (no IHDR header)")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if (width, height) != (w, h):
        raise InvalidRequest(f"{where}: expected {w}x{h} pixels, got {width}x{height}")
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
            if img.size != (w, h) or getattr(img, "n_frames", 1) != 1:
                raise InvalidRequest(
                    f"{where}: expected one {w}x{h} frame, got {img.size[0]}x{img.size[1]} "
                    f"with {getattr(img, 'n_frames', 1)} frames"
                )
            arr = np.asarray(img.convert("RGB"))
    except InvalidRequest:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise InvalidRequest(f"{where}: not a base64 PNG (does not decode: {str(e)[:80]})") from e
    if arr.shape != (h, w, 3):
        raise InvalidRequest(f"{where}: expected {w}x{h} pixels, got {arr.shape[1]}x{arr.shape[0]}")
    return arr


def decode_context(body: RolloutBody | DriveOpen, image_size, context_frames):
    """The client's base64 PNG frames and poses as arrays, with errors naming the field.

    The cheap checks (counts, the poses' shape; their range is the request model's) come before
    any image is decoded."""
    ctx = body.context
    if ctx is None:
        return None, None
    batch = len(ctx.frames)
    if len(ctx.poses) != batch:
        raise InvalidRequest(f"context.poses: expected {batch} samples (as context.frames), got {len(ctx.poses)}")
    counted: tuple[tuple[str, Sequence[Sequence[object]]], ...] = (("frames", ctx.frames), ("poses", ctx.poses))
    for name, rows in counted:
        for b, sample in enumerate(rows):
            if len(sample) != context_frames:
                raise InvalidRequest(f"context.{name}[{b}]: expected {context_frames} frames, got {len(sample)}")
    poses = np.asarray(ctx.poses, dtype=np.float64)  # [B, T, 3]: the model fixes 3 values per pose
    h, w = image_size
    frames = np.zeros((batch, context_frames, h, w, 3), np.uint8)
    for b, sample in enumerate(ctx.frames):
        for t, s in enumerate(sample):
            frames[b, t] = decode_frame(s, f"context.frames[{b}][{t}]", image_size)
    return frames, poses.astype(np.float32)


async def watch_disconnect(request: Request, cancelled: threading.Event, every_s: float = 0.25) -> None:
    """Set ``cancelled`` when the client of ``request`` goes away (its body is read already)."""
    while not cancelled.is_set():
        if await request.is_disconnected():
            cancelled.set()
            return
        await asyncio.sleep(every_s)


def wire_step(step: Step, with_frames: bool = True) -> StepEvent:
    """A backend's step as the wire's event: its typed event with the frames as base64 PNG and the
    trajectory as lists (a copy; the backend's event is left as it is)."""
    frames = [png_b64(f) for f in step.frames] if with_frames else None
    return step.event.model_copy(update={"frames": frames, "trajectory": step.trajectory.tolist()})


def as_json(model) -> str:
    """A wire model as JSON (unset optional fields left out; never NaN or Infinity)."""
    return dumps(model.model_dump(mode="json", exclude_none=True))


def error_response(status: int, kind: str, message: str, headers: dict | None = None) -> JSONResponse:
    """The one error shape of every answer that is not a success: ``{"error": {"kind", "message"}}``."""
    return JSONResponse(
        {"error": {"kind": kind, "message": message[:MAX_ERROR_CHARS]}}, status_code=status, headers=headers
    )


def bearer_token(request: Request) -> str:
    """The key of an ``Authorization: Bearer KEY`` header (empty without one)."""
    auth = request.headers.get("authorization", "")
    return auth[7:] if auth.lower().startswith("bearer ") else ""


class Refused(Exception):
    """An answer before any rollout runs: status, error kind, message and headers."""

    def __init__(self, status: int, kind: str, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.kind, self.message, self.headers = status, kind, message, headers


def refusal_of(e: BaseException, midway: bool) -> Refused:
    """How a failure of the rollout is answered (before the first step, or midway)."""
    when = "rollout failed midway" if midway else "rollout failed"
    if isinstance(e, Refused):
        return e
    if isinstance(e, InvalidRequest):
        return Refused(422, "invalid", str(e))
    if isinstance(e, BackendUnavailable):
        return Refused(503, "unavailable", str(e))
    if isinstance(e, Cancelled):  # the server cancelled it (its client is still here): try again
        if midway:
            return Refused(502, "backend", f"{when}: the server cancelled it ({e})")
        return Refused(503, "unavailable", f"{when}: the server cancelled it ({e})", {"Retry-After": "1"})
    if isinstance(e, SessionsUnavailable):
        wait = str(max(1, math.ceil(e.retry_after)))
        return Refused(503, "sessions", f"{when}: {e}" if midway else str(e), {"Retry-After": wait})
    if isinstance(e, BackendFailure):
        return Refused(502, "backend", f"{when}: {e}")
    return Refused(500, "internal", f"{when}: {e}")


class Slot:
    """One of ``max_concurrency`` rollouts in flight (of its key's ``max_concurrency_per_key``);
    :meth:`release` is the one way out (idempotent). It counts its streamed steps, for the
    ``Retry-After`` of the requests refused meanwhile."""

    def __init__(self, serving: RolloutServing, t_start: float, key: str, steps: int) -> None:
        self.serving, self.t_start, self.held = serving, t_start, True
        self.key, self.steps, self.done = key, steps, 0
        serving.slots.add(self)
        serving.metrics.active.inc()

    def step_done(self) -> None:
        self.done += 1

    def seconds_left(self, now: float, step_s: float) -> float:
        """When this rollout is likely to end: its own pace once it has streamed a step, else
        ``step_s`` (the recent pace of the gateway's rollouts) per step."""
        if self.done:
            step_s = (now - self.t_start) / self.done
        return step_s * max(self.steps - self.done, 0)

    def release(self) -> None:
        if self.held:
            self.held = False
            self.serving.slots.discard(self)
            self.serving.metrics.active.dec()
            seconds = time.perf_counter() - self.t_start
            self.serving.metrics.duration.observe(seconds)
            if self.done:  # the pace of rollouts, for the next Retry-After (a moving average)
                pace = seconds / self.done
                self.serving.step_s += 0.2 * (pace - self.serving.step_s)


class RolloutServing:
    """What ``POST /v1/rollouts`` runs (one per app, on ``app.state.rollouts``)."""

    def __init__(self, backend: Backend, settings: Settings, metrics: GatewayMetrics, image_size, context_frames: int):
        self.backend, self.settings, self.metrics = backend, settings, metrics
        self.image_size, self.context_frames = tuple(image_size), context_frames
        self.digests = settings.api_key_digests
        self.value_bound = json_value_bound(settings.max_batch, context_frames)
        self.limits = settings.request_limits(context_frames)
        self.slots: set[Slot] = set()
        self.step_s = 1.0  # seconds per rollout step, a moving average of the rollouts served
        self.body_bytes = 0  # request body bytes being read or parsed now (max_body_bytes_in_flight)
        self.per_key = settings.max_concurrency_per_key or settings.max_concurrency

    @property
    def active(self) -> int:
        return len(self.slots)

    def retry_after(self, key: str | None = None) -> str:
        """``Retry-After`` of a 429: seconds until the soonest rollout in flight (of ``key``, where
        its own cap refused the request) is likely to end, from the pace of each; 1 to 60."""
        now = time.perf_counter()
        left = [s.seconds_left(now, self.step_s) for s in self.slots if key is None or s.key == key]
        return str(min(60, max(1, math.ceil(min(left, default=1.0)))))

    def busy(self, key: str) -> Refused | None:
        """The 429 for a request of ``key`` when every slot, or every slot of its key, is taken."""
        s = self.settings
        if self.active >= s.max_concurrency:
            message = f"{self.active} rollouts in flight (max_concurrency {s.max_concurrency})"
            return Refused(429, "busy", message, {"Retry-After": self.retry_after()})
        mine = sum(slot.key == key for slot in self.slots)
        if self.digests and mine >= self.per_key:
            message = f"{mine} rollouts of this API key in flight (max_concurrency_per_key {self.per_key})"
            return Refused(429, "busy", message, {"Retry-After": self.retry_after(key)})
        return None

    def error(self, status: int, kind: str, message: str, headers=None) -> JSONResponse:
        self.metrics.errors.labels(kind=kind).inc()
        return error_response(status, kind, message, headers)

    def tenant(self, request: Request) -> str | None:
        """The caller as a tenant (``""`` without authentication), ``None`` for a missing or wrong
        key. A tenant is named by a digest of its key's digest, so that neither the key nor the
        digest a configuration may hold appears in the session store's keys or in logs."""
        if not self.digests:
            return ""
        key = bearer_token(request) or request.headers.get("x-api-key", "")
        # digests compared in constant time with every configured one (keys may be stored as digests)
        got = key_digest(key)
        if not any(hmac.compare_digest(got, d) for d in self.digests):
            return None
        return key_digest(f"disk-tenant:{got}")[:24]

    async def read_body(self, request: Request, key: str) -> tuple[bytes, int]:
        """The body, within the byte limits (read in chunks: a chunked body names no length), in
        ``body_timeout_s``. The checks that need no body come first, so that a request refused anyway
        costs no read: the media type, the slots (429), the declared length (413), the memory of the
        bodies being read now (503, ``max_body_bytes_in_flight``). The bytes stay counted until
        :meth:`__call__` has parsed them (:meth:`release_body`)."""
        s = self.settings
        media = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media != "application/json":
            # a web page may send text/plain, a form or no type cross-site without a CORS preflight
            raise Refused(
                415, "unsupported_media_type", f"Content-Type: must be application/json, got {media[:60] or 'none'}"
            )
        busy = self.busy(key)
        if busy is not None:
            raise busy
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > s.max_body_bytes:
            raise Refused(413, "too_large", f"body: must be <= {s.max_body_bytes} bytes, got {length[:20]}")
        chunks, size = [], 0

        def count(n: int) -> None:
            nonlocal size
            if self.body_bytes + n > s.max_body_bytes_in_flight:
                raise Refused(
                    503,
                    "busy",
                    f"request bodies in the gateway's memory would pass max_body_bytes_in_flight "
                    f"({s.max_body_bytes_in_flight} bytes)",
                    {"Retry-After": "1"},
                )
            self.body_bytes += n
            size += n

        async def read() -> None:
            async for chunk in request.stream():
                if size + len(chunk) > s.max_body_bytes:
                    raise Refused(413, "too_large", f"body: must be <= {s.max_body_bytes} bytes, got more")
                count(len(chunk))
                chunks.append(chunk)

        try:
            await asyncio.wait_for(read(), s.body_timeout_s)
        except ClientDisconnect:
            self.release_body(size)
            log.info("client disconnected mid-body after %d bytes (%s)", size, length and f"of {length}" or "chunked")
            raise Refused(499, "disconnected", "") from None
        except asyncio.TimeoutError:
            self.release_body(size)
            raise Refused(
                408, "body_timeout", f"body: not received within {s.body_timeout_s:g} s (body_timeout_s), {size} bytes"
            ) from None
        except BaseException:  # Refused, or the request cancelled: its bytes leave the budget
            self.release_body(size)
            raise
        raw = b"".join(chunks) or b"{}"
        values = raw.count(b",")
        if values > self.value_bound:
            self.release_body(size)
            raise Refused(
                413,
                "too_large",
                f"body: must hold <= {self.value_bound} JSON values (max_batch {s.max_batch}), got {values}",
            )
        return raw, size

    def release_body(self, size: int) -> None:
        self.body_bytes -= size

    def parse_body(self, raw: bytes) -> RolloutBody:
        """The body as the request model, or InvalidRequest naming the fields (run in a thread)."""
        try:
            return RolloutBody.model_validate_json(raw, context=self.limits)
        except ValidationError as e:
            raise InvalidRequest(describe_validation_error(e, flat=False)) from None

    async def __call__(self, request: Request) -> Response:
        t_start = time.perf_counter()
        slot: Slot | None = None
        try:
            key = self.tenant(request)
            if key is None:
                raise Refused(401, "unauthorized", "missing or wrong API key (Authorization: Bearer KEY or X-API-Key)")
            raw, size = await self.read_body(request, key)
            try:
                body = await asyncio.to_thread(self.parse_body, raw)  # off the event loop: large bodies take a while
            finally:
                self.release_body(size)
                del raw
            busy = self.busy(key)  # again: others may have taken the slots while this body was read
            if busy is not None:
                raise busy
            # the slot is taken before anything is awaited, so no more than max_concurrency get past here
            slot = Slot(self, t_start, key, body.steps)
            # decoding a client's PNG frames is real work: off the event loop
            frames, poses = await asyncio.to_thread(decode_context, body, self.image_size, self.context_frames)
            response, streamed = await self.start(request, body, frames, poses, slot, t_start)
            if streamed:
                slot = None  # the stream holds it now
            return response
        except Refused as e:
            if e.status == 499:
                self.metrics.errors.labels(kind="disconnected").inc()
                return Response(status_code=499)  # nobody reads it
            return self.error(e.status, e.kind, e.message, e.headers)
        except InvalidRequest as e:
            return self.error(422, "invalid", str(e))
        finally:
            if slot is not None:
                slot.release()

    async def start(
        self, request: Request, body: RolloutBody, frames, poses, slot: Slot, t_start: float
    ) -> tuple[Response, bool]:
        """Start the backend's stream; the first step decides the status code (an invalid request or
        no backend is answered before any byte of the stream). Returns the answer and whether it
        is a stream (which then holds ``slot``)."""
        cancelled = threading.Event()
        events = self.backend.stream(body, frames, poses, cancelled, tenant=slot.key)
        # until the stream starts (and for the whole of a non-streamed rollout) nothing else reads
        # the connection: a watcher notices a client that went away and cancels the rollout
        watcher = asyncio.create_task(watch_disconnect(request, cancelled))
        handed_off = False
        try:
            try:
                first = await events.__anext__()
            except StopAsyncIteration:
                first = None
            except Exception as e:  # noqa: BLE001 - answered before the stream
                if cancelled.is_set():
                    raise Refused(499, "disconnected", "the client went away before the first frame") from None
                raise refusal_of(e, midway=False) from None
            if first is not None:
                self.metrics.first_frame.observe(time.perf_counter() - t_start)
            if not body.stream:
                return await self.whole(events, first, cancelled, slot, body.disk.policy), False
            ndjson = NDJSON in request.headers.get("accept", "")
            stream = self.events(events, first, cancelled, slot, ndjson, body.disk.policy)
            handed_off = True  # the stream watches the connection, and closes the backend's stream
        finally:
            watcher.cancel()
            if not handed_off:
                cancelled.set()  # stops the backend if anything above broke off
                await events.aclose()
        if ndjson:
            return StreamingResponse((text async for _, text, _ in stream), media_type=NDJSON), True
        sse = (ServerSentEvent(text, event=kind, id=ident, sep="\n") async for kind, text, ident in stream)
        return EventSourceResponse(
            sse,
            ping=self.settings.sse_ping_s,
            sep="\n",
            ping_message_factory=lambda: ServerSentEvent(comment="ping", sep="\n"),
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        ), True

    async def whole(
        self, events: AsyncGenerator[Step, None], first, cancelled: threading.Event, slot: Slot, policy: Policy
    ) -> Response:
        """A non-streamed rollout: one JSON document (the slot stays with the handler)."""
        steps = []
        try:
            for ev in [first] if first is not None else []:
                self.metrics.observe_step(ev.event, policy)
                steps.append(wire_step(ev))
                slot.step_done()
            async for ev in events:
                self.metrics.observe_step(ev.event, policy)
                steps.append(wire_step(ev))
                slot.step_done()
        except Exception as e:  # noqa: BLE001
            if cancelled.is_set():
                raise Refused(499, "disconnected", f"the client went away after {len(steps)} steps") from None
            raise refusal_of(e, midway=True) from None
        try:
            text = as_json(RolloutResult(steps=steps, summary=summarize(steps)))
        except ValueError as e:  # a value that is not finite came out of the model
            raise Refused(500, "internal", f"rollout output is not valid JSON: {e}") from None
        return Response(text, media_type="application/json")

    async def events(
        self,
        events: AsyncGenerator[Step, None],
        first,
        cancelled: threading.Event,
        slot: Slot,
        ndjson: bool,
        policy: Policy,
    ):
        """The stream's events as (kind, text, id): a ``frame`` per step, then ``summary`` or ``error``;
        the text is the SSE data, or with ``ndjson`` a whole NDJSON line. It holds the slot and
        releases it when the stream ends, however it ends."""

        def text(kind: str, model) -> str:
            doc = model.model_dump(mode="json", exclude_none=True)
            return dumps({"event": kind, **doc}) + "\n" if ndjson else dumps(doc)

        steps = []
        try:
            pending = [first] if first is not None else []
            while True:
                ev = pending.pop() if pending else await anext(events, None)
                if ev is None:
                    break
                self.metrics.observe_step(ev.event, policy)
                event = wire_step(ev)
                out = text("frame", event)
                steps.append(event.model_copy(update={"frames": None}))
                slot.step_done()
                yield "frame", out, str(event.step)
            yield "summary", text("summary", summarize(steps)), None
        except asyncio.CancelledError:
            cancelled.set()
            self.metrics.errors.labels(kind="disconnected").inc()
            raise
        except Exception as e:  # noqa: BLE001 - reported in the stream
            cancelled.set()
            self.metrics.errors.labels(kind="midway").inc()
            kind = refusal_of(e, midway=True).kind
            error = ErrorEvent(
                kind=kind if kind in ("backend", "sessions") else "internal",
                message=f"rollout failed midway: {e}"[:MAX_ERROR_CHARS],
                steps_streamed=len(steps),
            )
            yield "error", text("error", error), None
        finally:
            cancelled.set()
            await events.aclose()
            slot.release()
