"""The FastAPI gateway: ``POST /v1/rollouts`` streams a rollout (SSE by default, NDJSON on
``Accept: application/x-ndjson``, one JSON document with ``"stream": false``), plus ``/healthz``,
``/readyz``, ``/metrics`` and the OpenAPI docs at ``/docs``.

Security and limits: optional API keys (``Authorization: Bearer KEY`` or ``X-API-Key``), a bound on
the body size (413), a concurrency limit answering 429 with ``Retry-After``, and the bounds of every
setting (422 naming the field). A client that disconnects cancels its rollout in the backend.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hmac
import io
import json
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, StreamingResponse
from pydantic import ValidationError

from ..schemas import RolloutBody, describe_validation_error
from ..service import InvalidRequest
from ..sessions import SessionsUnavailable
from ..settings import Settings, get_settings, key_digest
from .backends import Backend, BackendFailure, BackendUnavailable, StepEvent
from .metrics import GatewayMetrics

NDJSON = "application/x-ndjson"
STATIC = Path(__file__).resolve().parent / "static"


def png_b64(frame: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def decode_context(body: RolloutBody, image_size, context_frames):
    """The client's base64 PNG frames and poses as arrays, with errors naming the field.

    The cheap checks (counts, the poses' shape and range) come before any image is decoded."""
    import binascii

    from PIL import Image, UnidentifiedImageError

    ctx = body.context
    if ctx is None:
        return None, None
    batch = len(ctx.frames)
    if len(ctx.poses) != batch:
        raise InvalidRequest(f"context.poses: expected {batch} samples (as context.frames), got {len(ctx.poses)}")
    for b, sample in enumerate(ctx.frames):
        if len(sample) != context_frames:
            raise InvalidRequest(f"context.frames[{b}]: expected {context_frames} frames, got {len(sample)}")
    try:
        poses = np.asarray(ctx.poses, dtype=np.float64)
    except ValueError:  # ragged
        poses = np.zeros(0)
    if poses.shape != (batch, context_frames, 3):
        raise InvalidRequest(f"context.poses: expected shape [{batch}, {context_frames}, 3] (x, y, yaw per frame)")
    if not np.isfinite(poses).all() or np.abs(poses).max() > 1e4:
        raise InvalidRequest("context.poses: must be finite and within +-1e4")
    h, w = image_size
    frames = np.zeros((batch, context_frames, h, w, 3), np.uint8)
    for b, sample in enumerate(ctx.frames):
        for t, s in enumerate(sample):
            where = f"context.frames[{b}][{t}]"
            try:
                data = base64.b64decode(s, validate=True)
            except (binascii.Error, ValueError) as e:
                raise InvalidRequest(f"{where}: not a base64 PNG (not valid base64)") from e
            try:
                arr = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
            except (UnidentifiedImageError, OSError, ValueError) as e:
                raise InvalidRequest(f"{where}: not a base64 PNG (not an image)") from e
            if arr.shape != (h, w, 3):
                raise InvalidRequest(f"{where}: expected {w}x{h} pixels, got {arr.shape[1]}x{arr.shape[0]}")
            frames[b, t] = arr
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


def create_app(backend: Backend, settings: Optional[Settings] = None, image_size=(64, 128), context_frames=10) -> FastAPI:
    settings = settings or get_settings()

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await backend.start()
        yield
        await backend.close()

    app = FastAPI(title="DISK-Serve gateway", version="0.1.0", lifespan=lifespan,
                  description="Streams DISK rollouts of a driving world model (frames and ego poses).")
    metrics = GatewayMetrics(backend.server_states)
    digests = settings.api_key_digests
    active = {"n": 0}

    def error(status: int, kind: str, message: str, headers=None) -> JSONResponse:
        metrics.errors.labels(kind=kind).inc()
        return JSONResponse({"error": {"kind": kind, "message": message}}, status_code=status, headers=headers)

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

    @app.get("/v1/camera")
    async def camera():
        """The front camera of the world (pinhole): what a viewer needs to draw poses on frames."""
        from ..world.scenes import Camera

        c = Camera(image_size=tuple(image_size))
        return {"image_size": list(image_size), "intrinsics": c.intrinsics.tolist(),
                "rotation": c.rotation.tolist(), "position": c.position.tolist()}

    @app.get("/v1/scenarios")
    async def scenarios():
        """The built-in scenario presets (``scenario``) and the seed ranges of the world's splits
        (``scenario_seed``: the validation range holds scenes the packaged model never saw)."""
        from ..world.scenes import SCENARIOS, SPLITS

        return {"scenarios": sorted(SCENARIOS), "splits": {k: list(v) for k, v in SPLITS.items()}}

    @app.get("/healthz")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz")
    async def readyz():
        ok = await backend.ready()
        doc = {"ready": ok, "backend": backend.name}
        if backend.sessions is not None:
            # reported, not required: without the session store only session requests fail (503),
            # so a gateway stays ready for the others
            doc["sessions"] = {"store": backend.sessions.name,
                               "available": await asyncio.to_thread(backend.sessions.available)}
        return JSONResponse(doc, status_code=200 if ok else 503)

    @app.get("/metrics")
    async def metrics_endpoint():
        return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4")

    @app.post("/v1/rollouts")
    async def rollouts(request: Request):
        t_start = time.perf_counter()
        if not authorized(request):
            return error(401, "unauthorized", "missing or wrong API key (Authorization: Bearer KEY or X-API-Key)")
        length = request.headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > settings.max_body_bytes:
            return error(413, "too_large", f"body: must be <= {settings.max_body_bytes} bytes, got {length}")
        # read in chunks and stop at the limit: a chunked body names no length beforehand
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > settings.max_body_bytes:
                return error(413, "too_large", f"body: must be <= {settings.max_body_bytes} bytes, got more")
            chunks.append(chunk)
        raw = b"".join(chunks)
        try:
            body = RolloutBody.model_validate_json(raw or b"{}")
        except ValidationError as e:
            return error(422, "invalid", describe_validation_error(e, flat=False))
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
            return {"steps": steps, "summary": summary(steps)}

        watcher.cancel()  # from here the streaming response watches the connection itself
        ndjson = NDJSON in request.headers.get("accept", "")

        def frame(kind: str, doc: dict) -> str:
            if ndjson:
                return json.dumps({"event": kind, **doc}) + "\n"
            return f"event: {kind}\ndata: {json.dumps(doc)}\n\n"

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
                yield frame("error", {"kind": kind, "message": f"rollout failed midway: {e}", "steps_streamed": len(docs)})
            finally:
                cancelled.set()
                await events.aclose()
                finish()

        return StreamingResponse(body_stream(), media_type=NDJSON if ndjson else "text/event-stream")

    install_openapi(app)
    app.state.metrics = metrics
    app.state.active = active
    return app


def install_openapi(app: FastAPI) -> None:
    """The OpenAPI document, with the request body of ``POST /v1/rollouts`` (the route reads the raw
    body itself, for the size limit and the order of its checks) and its answers."""
    from fastapi.openapi.utils import get_openapi

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        body = RolloutBody.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(body.pop("$defs", {}))
        schemas["RolloutBody"] = body
        schemas["Error"] = {"type": "object", "properties": {"error": {"type": "object", "properties": {
            "kind": {"type": "string"}, "message": {"type": "string", "description": "names the field and the limit"}}}}}
        err = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
        op = doc["paths"]["/v1/rollouts"]["post"]
        op["requestBody"] = {"required": False, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/RolloutBody"}}}}
        op["responses"] = {
            "200": {"description": "the rollout: SSE events frame / summary / error (NDJSON on Accept: "
                                   "application/x-ndjson; one JSON document with stream false)",
                    "content": {"text/event-stream": {}, NDJSON: {}, "application/json": {}}},
            "401": {"description": "missing or wrong API key", **err},
            "413": {"description": "body too large", **err},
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
