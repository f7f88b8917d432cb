"""The FastAPI gateway: ``POST /v1/rollouts`` streams a rollout (SSE by default, NDJSON on
``Accept: application/x-ndjson``, one JSON document with ``"stream": false``), plus ``/healthz``,
``/readyz``, ``/metrics``, ``/v1/camera``, ``/v1/scenarios``, the viewer at ``/`` and the OpenAPI
docs at ``/docs``.

Each route hands off to an object kept on ``app.state``: ``rollouts`` (:class:`RolloutServing`, the
rollout handler of :mod:`.rollouts`: keys, limits, the strict request model, the stream), ``backend``
and ``metrics``. Every answer's schema in the OpenAPI document comes from the wire models of
:mod:`disk_client.protocol`.

Security and limits: optional API keys (``Authorization: Bearer KEY`` or ``X-API-Key``),
``Content-Type: application/json`` required (415), bounds on the body's size and on its JSON values
(413), a concurrency limit answering 429 with ``Retry-After``, 422 naming the field, PNG frames
checked by their header before decoding, CORS only for the origins of ``DISK_CORS_ORIGINS``, and JSON
out without NaN or Infinity.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request, WebSocket
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from disk_client.protocol import (
    EVENTS,
    NDJSON,
    SSE,
    CameraInfo,
    ErrorBody,
    Health,
    Readiness,
    RolloutBody,
    RolloutResult,
    ScenarioInfo,
)

from ..settings import Settings, get_settings
from .backends import Backend
from .drive import DriveServing
from .flow import SendTimeout
from .metrics import GatewayMetrics
from .observe import install as install_observability
from .rollouts import (  # noqa: F401 - the gateway's API
    RolloutServing,
    bearer_token,
    decode_context,
    decode_frame,
    dumps,
    error_response,
    png_b64,
)

STATIC = Path(__file__).resolve().parent / "static"
router = APIRouter()


def _errors(*codes: int) -> dict:
    what = {
        400: "a malformed X-Request-ID header (its length and characters)",
        401: "missing or wrong API key",
        413: "body too large (bytes, or JSON values for the server's max_batch)",
        415: "Content-Type is not application/json",
        422: "a field out of range, of the wrong type, or a context that does not decode",
        429: "too many rollouts in flight (Retry-After)",
        502: "a non-streamed rollout failed midway on its server",
        503: "no backend server can take the rollout, or (kind sessions) the session store cannot be reached "
        "for a request with session_id",
    }
    return {c: {"model": ErrorBody, "description": what[c]} for c in codes}


def _stream_content() -> dict:
    """The 200 answer's streamed content types: each SSE event as OpenAPI 3.2 models one (``event``,
    ``id``, ``data`` a JSON document of the event's model), one alternative per event."""
    ref = "#/components/schemas/{}".format
    sse = {
        "oneOf": [
            {
                "type": "object",
                "required": ["event", "data"],
                "properties": {
                    "event": {"const": kind},
                    "id": {"type": "string"},
                    "data": {
                        "type": "string",
                        "contentMediaType": "application/json",
                        "contentSchema": {"$ref": ref(model.__name__)},
                    },
                },
            }
            for kind, model in EVENTS.items()
        ]
    }
    names = ", ".join(f"{k} ({m.__name__})" for k, m in EVENTS.items())
    return {
        "description": f"the rollout: SSE events {names}, an id per frame, keep-alive comments; NDJSON on Accept: "
        'application/x-ndjson ({"event": kind, ...the event\'s fields} per line); one RolloutResult '
        "with stream false",
        "content": {SSE: {"schema": sse}, NDJSON: {}},
    }


@router.get("/", include_in_schema=False)
async def viewer():
    return HTMLResponse((STATIC / "index.html").read_text())


@router.get("/v1/camera", response_model=CameraInfo)
async def camera(request: Request):
    """The front camera of the world (pinhole): what a viewer needs to draw poses on frames."""
    from disk_client.camera import Camera

    size = request.app.state.rollouts.image_size
    c = Camera(image_size=tuple(size))
    return CameraInfo(
        image_size=list(size),
        intrinsics=c.intrinsics.tolist(),
        rotation=c.rotation.tolist(),
        position=c.position.tolist(),
    )


@router.get("/v1/scenarios", response_model=ScenarioInfo)
async def scenarios():
    """The built-in scenario presets (``scenario``) and the seed ranges of the world's splits
    (``scenario_seed``: the validation range holds scenes the packaged model never saw)."""
    from ..world import SCENARIOS, SPLITS

    return ScenarioInfo(scenarios=sorted(SCENARIOS), splits={k: list(v) for k, v in SPLITS.items()})


@router.get("/healthz", response_model=Health)
async def healthz():
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "no backend server is reachable"}},
)
async def readyz(request: Request):
    backend: Backend = request.app.state.backend
    ok = await backend.ready()
    doc = {"ready": ok, "backend": backend.name}
    if backend.sessions is not None:
        # reported, not required: without the session store only session requests fail (503), so a
        # gateway stays ready for the others
        doc["sessions"] = {
            "store": backend.sessions.name,
            "available": await asyncio.to_thread(backend.sessions.available),
        }
    return JSONResponse(doc, status_code=200 if ok else 503)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={
        200: {"description": "Prometheus text format 0.0.4", "content": {"text/plain": {"schema": {"type": "string"}}}},
        401: {"model": ErrorBody, "description": "metrics_key is set and the request does not carry it"},
    },
)
async def metrics_endpoint(request: Request):
    """The gateway's metrics; public unless ``metrics_key`` is set (then ``Authorization: Bearer KEY``)."""
    want = request.app.state.metrics_key
    if want:
        if not hmac.compare_digest(bearer_token(request).encode(), want.encode()):
            return error_response(
                401, "unauthorized", "/metrics: missing or wrong metrics_key (Authorization: Bearer KEY)"
            )
    return PlainTextResponse(request.app.state.metrics.render(), media_type="text/plain; version=0.0.4")


# what each status means to a client, for the routes' own HTTP errors (an unknown path, a method)
HTTP_KINDS = {404: "not_found", 405: "method_not_allowed"}


@router.post(
    "/v1/rollouts",
    response_model=RolloutResult,
    responses={200: _stream_content(), **_errors(400, 401, 413, 415, 422, 429, 502, 503)},
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/RolloutBody"}}},
        }
    },
)
async def rollouts(request: Request):
    """A rollout (the body is read by the handler itself, for the size limit and the order of its checks)."""
    return await request.app.state.rollouts(request)


@router.websocket("/v1/drive")
async def drive(websocket: WebSocket):
    """A closed-loop driving session (see disk.gateway.drive)."""
    await websocket.app.state.drive(websocket)


def create_app(
    backend: Backend, settings: Settings | None = None, image_size=(64, 128), context_frames=10, tracer_provider=None
) -> FastAPI:
    settings = settings or get_settings()

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await backend.start()
        yield
        await backend.close()

    app = FastAPI(
        title="DISK-Serve gateway",
        version="0.1.0",
        lifespan=lifespan,
        description="Streams DISK rollouts of a driving world model (frames and ego poses).",
    )
    origins = settings.cors_origin_list
    if origins:  # off by default: no CORS headers, so a browser lets no other origin read an answer
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Content-Type", "Authorization", "X-API-Key", "Accept", "X-Request-ID"],
            expose_headers=["X-Request-ID"],
            max_age=600,
        )
    metrics = GatewayMetrics(backend.server_states)
    # a client that takes no bytes of its stream for send_timeout_s loses it (disk.gateway.flow)
    app.add_middleware(
        SendTimeout, timeout_s=settings.send_timeout_s, on_stall=metrics.errors.labels(kind="stalled").inc
    )
    app.state.backend = backend
    app.state.metrics = metrics
    app.state.metrics_key = settings.metrics_key

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        # 404 / 405 and the like in our error shape (FastAPI's own is {"detail": ...})
        kind = HTTP_KINDS.get(exc.status_code, "http")
        message = f"{request.method} {request.url.path[:200]}: {exc.detail}"
        return error_response(exc.status_code, kind, message, getattr(exc, "headers", None))

    app.state.rollouts = RolloutServing(backend, settings, metrics, image_size, context_frames)
    limits = {**settings.request_limits(context_frames), "image_size": tuple(image_size)}
    app.state.drive = DriveServing(backend, settings, metrics, app.state.rollouts.tenant, limits)
    app.router.routes.extend(router.routes)  # flat, so that app.routes lists each path
    install_openapi(app, settings, context_frames)
    # request ids, log lines, the backend's events counted, traces (disk.gateway.observe)
    install_observability(app, settings, backend, metrics, tracer_provider)
    return app


def _bound(prop: dict, **limits) -> None:
    """Set JSON-schema limits on a property (on its non-null branch when it is optional)."""
    target = next((p for p in prop.get("anyOf", ()) if p.get("type") != "null"), prop)
    for k, v in limits.items():
        target.pop("exclusiveMaximum", None) if k == "maximum" else None
        target[k] = v


def install_openapi(app: FastAPI, settings: Settings, context_frames: int) -> None:
    """The OpenAPI document, generated from the routes' models, with the request body of
    ``POST /v1/rollouts`` and the stream's events (their models, which no route returns directly)
    added, and the body's schema carrying this server's own limits (``max_rollout_steps``,
    ``max_batch``, the context length)."""
    from fastapi.openapi.utils import get_openapi

    from ..world import SCENARIOS

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        documented: tuple[type[BaseModel], ...] = (RolloutBody, *EVENTS.values())
        for model in documented:
            s = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(s.pop("$defs", {}))
            schemas[model.__name__] = s
        props, most = schemas["RolloutBody"]["properties"], settings.max_batch
        _bound(props["steps"], maximum=settings.max_rollout_steps)
        _bound(props["batch"], maximum=most)
        _bound(props["trace_sample"], maximum=most - 1)
        _bound(props["seed_states"], maxItems=most)
        _bound(props["scenario"], enum=sorted(SCENARIOS))
        ctx = schemas["ClientContext"]["properties"]
        for key in ("frames", "poses"):
            _bound(ctx[key], maxItems=most)
            _bound(ctx[key]["items"], minItems=context_frames, maxItems=context_frames)
        document_contract(doc, settings)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend the schema


# what only POST /v1/rollouts requires when api_keys is set: every other route is public (with
# metrics_key, /metrics requires that key instead)
PUBLIC_ROUTES = ("/", "/healthz", "/readyz", "/metrics", "/v1/camera", "/v1/scenarios", "/docs", "/openapi.json")

EXAMPLES = {
    "scenario": {
        "summary": "a preset scenario, four rollout steps, DISK",
        "value": {"steps": 4, "scenario": "left_curve", "seed": 7, "disk": {"policy": "disk"}},
    },
    "session": {
        "summary": "the next request of a session (seeded from its last summaries)",
        "value": {"steps": 8, "session_id": "drive-42", "disk": {"policy": "error_control", "budget": 30}},
    },
    "whole": {"summary": "one JSON document instead of a stream", "value": {"steps": 2, "stream": False}},
}


def document_contract(doc: dict, settings: Settings) -> None:
    """The parts of the contract FastAPI does not write itself: the API key schemes (required by
    ``POST /v1/rollouts`` only, where keys are configured), the headers of every answer
    (``X-Request-ID``; ``Retry-After`` on 429 and 503), and request examples."""
    doc["components"]["securitySchemes"] = {
        "bearer": {"type": "http", "scheme": "bearer", "description": "an API key of api_keys"},
        "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key", "description": "an API key of api_keys"},
    }
    request_id = {
        "description": "the request's id (the client's X-Request-ID when it sent a valid one), in the logs too",
        "schema": {"type": "string"},
    }
    retry = {"description": "seconds to wait before trying again", "schema": {"type": "integer", "minimum": 1}}
    post = doc["paths"]["/v1/rollouts"]["post"]
    if settings.api_key_digests:
        post["security"] = [{"bearer": []}, {"apiKey": []}]
    if settings.metrics_key:
        doc["paths"]["/metrics"]["get"]["security"] = [{"bearer": []}]
    post["requestBody"]["content"]["application/json"]["examples"] = EXAMPLES
    post.setdefault("parameters", []).append(
        {
            "name": "X-Request-ID",
            "in": "header",
            "required": False,
            "description": "an id of the client's own for this request (1-128 characters: letters, digits, -_.:)",
            "schema": {"type": "string", "maxLength": 128},
        }
    )
    for path in doc["paths"].values():
        for op in path.values():
            for status, answer in op.get("responses", {}).items():
                headers = answer.setdefault("headers", {})
                headers["X-Request-ID"] = request_id
                if status in ("429", "503"):
                    headers["Retry-After"] = retry
