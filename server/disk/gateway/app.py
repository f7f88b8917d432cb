"""The FastAPI gateway: ``POST /v1/rollouts`` streams a rollout (SSE by default, NDJSON on
``Accept: application/x-ndjson``, one JSON document with ``"stream": false``), plus ``/healthz``,
``/readyz``, ``/metrics`` and the OpenAPI docs at ``/docs``.

Security and limits: optional API keys (``Authorization: Bearer KEY`` or ``X-API-Key``),
``Content-Type: application/json`` required (415), bounds on the body's size and on its JSON values
(413), a concurrency limit answering 429 with ``Retry-After``, the strict request model of
:mod:`disk.schemas` (422 naming the field; validated off the event loop, errors bounded), PNG frames
checked by their header before decoding, CORS only for the origins of ``DISK_CORS_ORIGINS``, and JSON
out without NaN or Infinity. A client that disconnects cancels its rollout in the backend.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hmac
import io
import json
import logging
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

from ..schemas import (MAX_ERROR_CHARS, CameraInfo, ErrorBody, Health, Readiness, RolloutBody, ScenarioInfo,
                       describe_validation_error, json_value_bound)
from ..service import InvalidRequest
from ..sessions import SessionsUnavailable
from ..settings import Settings, get_settings, key_digest
from .backends import Backend, BackendFailure, BackendUnavailable, StepEvent
from .metrics import GatewayMetrics
from .observe import install as install_observability

NDJSON = "application/x-ndjson"
log = logging.getLogger("disk.gateway")


def dumps(doc) -> str:
    """JSON out: never NaN or Infinity (not JSON); a value that is not finite raises ValueError."""
    return json.dumps(doc, allow_nan=False)
STATIC = Path(__file__).resolve().parent / "static"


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
        kind = next((k for sig, k in ((b"\xff\xd8\xff", "JPEG"), (b"GIF8", "GIF"), (b"BM", "BMP"),
                                       (b"RIFF", "RIFF/WebP")) if data.startswith(sig)), "not an image")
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
                raise InvalidRequest(f"{where}: expected one {w}x{h} frame, got {img.size[0]}x{img.size[1]} "
                                     f"with {getattr(img, 'n_frames', 1)} frames")
            arr = np.asarray(img.convert("RGB"))
    except InvalidRequest:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise InvalidRequest(f"{where}: not a base64 PNG (does not decode: {str(e)[:80]})") from e
    if arr.shape != (h, w, 3):
        raise InvalidRequest(f"{where}: expected {w}x{h} pixels, got {arr.shape[1]}x{arr.shape[0]}")
    return arr


def decode_context(body: RolloutBody, image_size, context_frames):
    """The client's base64 PNG frames and poses as arrays, with errors naming the field.

    The cheap checks (counts, the poses' shape; their range is the request model's) come before
    any image is decoded."""
    ctx = body.context
    if ctx is None:
        return None, None
    batch = len(ctx.frames)
    if len(ctx.poses) != batch:
        raise InvalidRequest(f"context.poses: expected {batch} samples (as context.frames), got {len(ctx.poses)}")
    for name, rows in (("frames", ctx.frames), ("poses", ctx.poses)):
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


def event_doc(ev: StepEvent, with_frames: bool = True) -> dict:
    doc = {
        "step": ev.step,
        "poses": ev.trajectory.tolist(),
        "summaries": ev.info["seed_states"],
        "evaluations": ev.info["evaluations"],
        "decisions": ev.info["decisions"],
        "gate_triggers": ev.info["gate_triggers"],
        "warmup": ev.info["warmup"],
        "theta": ev.info["theta"],
        "beta": ev.info["beta"],
        "timings": ev.info["timings"],
    }
    if with_frames:
        doc["frames"] = [png_b64(f) for f in ev.frames]
    if ev.trace is not None:
        doc["trace"] = ev.trace
    return doc


def create_app(backend: Backend, settings: Optional[Settings] = None, image_size=(64, 128), context_frames=10,
               tracer_provider=None) -> FastAPI:
    settings = settings or get_settings()

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await backend.start()
        yield
        await backend.close()

    app = FastAPI(title="DISK-Serve gateway", version="0.1.0", lifespan=lifespan,
                  description="Streams DISK rollouts of a driving world model (frames and ego poses).")
    origins = settings.cors_origin_list
    if origins:  # off by default: no CORS headers, so a browser lets no other origin read an answer
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST"],
                           allow_headers=["Content-Type", "Authorization", "X-API-Key", "Accept", "X-Request-ID"],
                           expose_headers=["X-Request-ID"], max_age=600)
    metrics = GatewayMetrics(backend.server_states)
    digests = settings.api_key_digests
    active = {"n": 0}

    def error(status: int, kind: str, message: str, headers=None) -> JSONResponse:
        metrics.errors.labels(kind=kind).inc()
        return JSONResponse({"error": {"kind": kind, "message": message[:MAX_ERROR_CHARS]}}, status_code=status, headers=headers)

    def authorized(request: Request) -> bool:
        if not digests:
            return True
        auth = request.headers.get("authorization", "")
        key = auth[7:] if auth.lower().startswith("bearer ") else request.headers.get("x-api-key", "")
        # digests compared in constant time with every configured one (keys may be stored as digests)
        got = key_digest(key)
        return any(hmac.compare_digest(got, d) for d in digests)

    @app.get("/", include_in_schema=False)
    async def viewer():
        return HTMLResponse((STATIC / "index.html").read_text())

    @app.get("/v1/camera", response_model=CameraInfo)
    async def camera():
        """The front camera of the world (pinhole): what a viewer needs to draw poses on frames."""
        from ..world import Camera

        c = Camera(image_size=tuple(image_size))
        return {"image_size": list(image_size), "intrinsics": c.intrinsics.tolist(),
                "rotation": c.rotation.tolist(), "position": c.position.tolist()}

    @app.get("/v1/scenarios", response_model=ScenarioInfo)
    async def scenarios():
        """The built-in scenario presets (``scenario``) and the seed ranges of the world's splits
        (``scenario_seed``: the validation range holds scenes the packaged model never saw)."""
        from ..world import SCENARIOS, SPLITS

        return {"scenarios": sorted(SCENARIOS), "splits": {k: list(v) for k, v in SPLITS.items()}}

    @app.get("/healthz", response_model=Health)
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", response_model=Readiness,
             responses={503: {"model": Readiness, "description": "no backend server is reachable"}})
    async def readyz():
        ok = await backend.ready()
        doc = {"ready": ok, "backend": backend.name}
        if backend.sessions is not None:
            # reported, not required: without the session store only session requests fail (503),
            # so a gateway stays ready for the others
            doc["sessions"] = {"store": backend.sessions.name,
                               "available": await asyncio.to_thread(backend.sessions.available)}
        return JSONResponse(doc, status_code=200 if ok else 503)

    @app.get("/metrics", response_class=PlainTextResponse,
             responses={200: {"description": "Prometheus text format 0.0.4",
                              "content": {"text/plain": {"schema": {"type": "string"}}}}})
    async def metrics_endpoint():
        return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4")

    value_bound = json_value_bound(settings.max_batch, context_frames)
    limits = settings.request_limits(context_frames)

    def parse_body(raw: bytes) -> RolloutBody:
        """The body as the request model, or InvalidRequest naming the fields (run in a thread)."""
        try:
            return RolloutBody.model_validate_json(raw, context=limits)
        except ValidationError as e:
            raise InvalidRequest(describe_validation_error(e, flat=False)) from None

    @app.post("/v1/rollouts", response_class=JSONResponse)
    async def rollouts(request: Request):
        t_start = time.perf_counter()
        if not authorized(request):
            return error(401, "unauthorized", "missing or wrong API key (Authorization: Bearer KEY or X-API-Key)")
        media = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media != "application/json":
            # a web page may send text/plain, a form or no type cross-site without a CORS preflight
            return error(415, "unsupported_media_type",
                         f"Content-Type: must be application/json, got {media[:60] or 'none'}")
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > settings.max_body_bytes:
            return error(413, "too_large", f"body: must be <= {settings.max_body_bytes} bytes, got {length[:20]}")
        # read in chunks and stop at the limit: a chunked body names no length beforehand
        chunks, size = [], 0
        try:
            async for chunk in request.stream():
                size += len(chunk)
                if size > settings.max_body_bytes:
                    return error(413, "too_large", f"body: must be <= {settings.max_body_bytes} bytes, got more")
                chunks.append(chunk)
        except ClientDisconnect:
            log.info("client disconnected mid-body after %d bytes (%s)", size, length and f"of {length}" or "chunked")
            metrics.errors.labels(kind="disconnected").inc()
            return Response(status_code=499)  # nobody reads it
        raw = b"".join(chunks) or b"{}"
        values = raw.count(b",")
        if values > value_bound:
            return error(413, "too_large", f"body: must hold <= {value_bound} JSON values "
                                           f"(max_batch {settings.max_batch}), got {values}")
        try:
            # off the event loop: a large body takes a while to validate
            body = await asyncio.to_thread(parse_body, raw)
        except InvalidRequest as e:
            return error(422, "invalid", str(e))
        if active["n"] >= settings.max_concurrency:
            return error(429, "busy", f"{active['n']} rollouts in flight (max_concurrency {settings.max_concurrency})",
                         headers={"Retry-After": "1"})
        # the slot is taken before anything is awaited, so no more than max_concurrency get past here
        active["n"] += 1
        metrics.active.inc()

        def release():
            active["n"] -= 1
            metrics.active.dec()

        try:
            # decoding a client's PNG frames is real work: off the event loop
            frames, poses = await asyncio.to_thread(decode_context, body, image_size, context_frames)
        except InvalidRequest as e:
            release()
            return error(422, "invalid", str(e))
        except BaseException:
            release()
            raise
        req = body  # a RolloutBody is a RolloutRequest
        cancelled = threading.Event()
        events = backend.stream(req, frames, poses, cancelled)
        # until the stream starts (and for the whole of a non-streamed rollout) nothing else reads
        # the connection: a watcher notices a client that went away and cancels the rollout
        watcher = asyncio.create_task(watch_disconnect(request, cancelled))
        # the first step decides the status code: an invalid request or no backend is answered
        # before any byte of the stream
        try:
            first = await events.__anext__()
        except StopAsyncIteration:
            first = None
        except Exception as e:  # noqa: BLE001 - answered before the stream
            watcher.cancel()
            release()
            await events.aclose()
            if cancelled.is_set():
                return error(499, "disconnected", "the client went away before the first frame")
            if isinstance(e, InvalidRequest):
                return error(422, "invalid", str(e))
            if isinstance(e, BackendUnavailable):
                return error(503, "unavailable", str(e))
            if isinstance(e, SessionsUnavailable):
                return error(503, "sessions", str(e), headers={"Retry-After": "5"})
            if isinstance(e, BackendFailure):
                return error(502, "backend", f"rollout failed: {e}")
            return error(500, "internal", f"rollout failed: {e}")
        except BaseException:  # the request task itself cancelled (shutdown)
            watcher.cancel()
            cancelled.set()
            release()
            raise
        if first is not None:
            metrics.first_frame.observe(time.perf_counter() - t_start)

        async def all_events():
            if first is not None:
                yield first
            async for ev in events:
                yield ev

        def finish():
            release()
            metrics.duration.observe(time.perf_counter() - t_start)

        if not body.stream:
            steps = []
            try:
                async for ev in all_events():
                    metrics.observe_step(ev)
                    steps.append(event_doc(ev))
            except Exception as e:  # noqa: BLE001
                if cancelled.is_set():
                    return error(499, "disconnected", f"the client went away after {len(steps)} steps")
                if isinstance(e, BackendFailure):
                    return error(502, "backend", f"rollout failed midway: {e}")
                if isinstance(e, SessionsUnavailable):
                    return error(503, "sessions", f"rollout failed midway: {e}", headers={"Retry-After": "5"})
                return error(500, "internal", f"rollout failed midway: {e}")
            finally:
                watcher.cancel()
                cancelled.set()  # stops the backend if anything above broke off
                await events.aclose()
                finish()
            try:
                text = dumps({"steps": steps, "summary": summary(steps)})
            except ValueError as e:  # a value that is not finite came out of the model
                return error(500, "internal", f"rollout output is not valid JSON: {e}")
            return Response(text, media_type="application/json")

        watcher.cancel()  # from here the streaming response watches the connection itself
        ndjson = NDJSON in request.headers.get("accept", "")

        def frame(kind: str, doc: dict) -> str:
            if ndjson:
                return dumps({"event": kind, **doc}) + "\n"
            return f"event: {kind}\ndata: {dumps(doc)}\n\n"

        async def body_stream():
            docs = []
            try:
                async for ev in all_events():
                    metrics.observe_step(ev)
                    doc = event_doc(ev)
                    docs.append({k: v for k, v in doc.items() if k != "frames"})
                    yield frame("frame", doc)
                yield frame("summary", summary(docs))
            except asyncio.CancelledError:
                cancelled.set()
                metrics.errors.labels(kind="disconnected").inc()
                raise
            except Exception as e:  # noqa: BLE001 - reported in the stream
                cancelled.set()
                metrics.errors.labels(kind="midway").inc()
                kind = "backend" if isinstance(e, BackendFailure) else "sessions" if isinstance(e, SessionsUnavailable) else "internal"
                yield frame("error", {"kind": kind, "message": f"rollout failed midway: {e}"[:MAX_ERROR_CHARS],
                                      "steps_streamed": len(docs)})
            finally:
                cancelled.set()
                await events.aclose()
                finish()

        return StreamingResponse(body_stream(), media_type=NDJSON if ndjson else "text/event-stream")

    install_openapi(app, settings, context_frames)
    # request ids, log lines, the backend's events counted, traces (disk.gateway.observe)
    install_observability(app, settings, backend, metrics, tracer_provider)
    app.state.metrics = metrics
    app.state.active = active
    return app


def _bound(prop: dict, **limits) -> None:
    """Set JSON-schema limits on a property (on its non-null branch when it is optional)."""
    target = next((p for p in prop.get("anyOf", ()) if p.get("type") != "null"), prop)
    for k, v in limits.items():
        target.pop("exclusiveMaximum", None) if k == "maximum" else None
        target[k] = v


def install_openapi(app: FastAPI, settings: Settings, context_frames: int) -> None:
    """The OpenAPI document, with the request body of ``POST /v1/rollouts`` (the route reads the raw
    body itself, for the size limit and the order of its checks) and its answers. The body's schema
    carries this server's own limits (``max_rollout_steps``, ``max_batch``, the context length)."""
    from ..world import SCENARIOS
    from fastapi.openapi.utils import get_openapi

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        body = RolloutBody.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(body.pop("$defs", {}))
        schemas["RolloutBody"] = body
        props, most = body["properties"], settings.max_batch
        _bound(props["steps"], maximum=settings.max_rollout_steps)
        _bound(props["batch"], maximum=most)
        _bound(props["trace_sample"], maximum=most - 1)
        _bound(props["seed_states"], maxItems=most)
        _bound(props["scenario"], enum=sorted(SCENARIOS))
        ctx = schemas["ClientContext"]["properties"]
        for key in ("frames", "poses"):
            _bound(ctx[key], maxItems=most)
            _bound(ctx[key]["items"], minItems=context_frames, maxItems=context_frames)
        error_schema = ErrorBody.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(error_schema.pop("$defs", {}))
        schemas["ErrorBody"] = error_schema
        err = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
        op = doc["paths"]["/v1/rollouts"]["post"]
        op["requestBody"] = {"required": False, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/RolloutBody"}}}}
        op["responses"] = {
            "200": {"description": "the rollout: SSE events frame / summary / error (NDJSON on Accept: "
                                   "application/x-ndjson; one JSON document with stream false)",
                    "content": {"text/event-stream": {}, NDJSON: {}, "application/json": {}}},
            "400": {"description": "a malformed X-Request-ID header (its length and characters)", **err},
            "401": {"description": "missing or wrong API key", **err},
            "413": {"description": "body too large (bytes, or JSON values for the server's max_batch)", **err},
            "415": {"description": "Content-Type is not application/json", **err},
            "422": {"description": "a field out of range, of the wrong type, or a context that does not decode", **err},
            "429": {"description": "too many rollouts in flight (Retry-After)", **err},
            "502": {"description": "a non-streamed rollout failed midway on its server", **err},
            "503": {"description": "no backend server can take the rollout, or (kind sessions) the session store "
                                   "cannot be reached for a request with session_id", **err},
        }
        app.openapi_schema = doc
        return doc

    app.openapi = openapi


def summary(docs: list[dict]) -> dict:
    if not docs:
        return {"steps": 0}
    ev = {b: float(np.mean([np.mean(d["evaluations"][b]) for d in docs])) for b in ("trajectory", "vision")}
    return {
        "steps": len(docs),
        "mean_evaluations_per_step": ev,
        "seed_states": docs[-1]["summaries"],
    }
