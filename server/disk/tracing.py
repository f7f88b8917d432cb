"""Traces with OpenTelemetry (the optional ``otel`` extra: ``pip install 'disk-serve[otel]'``).

The gateway: a span per HTTP request (FastAPI instrumentation; not for ``/healthz``, ``/readyz``,
``/metrics``) and, inside it, a span per rollout's gRPC stream to Triton (``ModelStreamInfer``; gRPC
client instrumentation, which also sends the trace context to Triton in the call's metadata). On
with ``DISK_OTEL_EXPORTER`` (``otlp``: to ``DISK_OTEL_ENDPOINT``; ``console``), or with a tracer
provider of the caller's (tests: an in-memory exporter).

Triton: its own trace mode (:func:`disk.triton.launcher.trace_args`, ``disk triton`` with
``DISK_TRITON_TRACE``): ``triton`` writes a JSON trace of each ``disk_rollout`` request (with its
request id) to a file; ``opentelemetry`` exports Triton's spans (the request, its compute) under the
gateway's, and the orchestrator adds its own: see below.
"""

from __future__ import annotations

import contextlib
import json
from typing import Any

EXTRA = "the otel extra is not installed: pip install 'disk-serve[otel]'"
UNTRACED_PATHS = "healthz,readyz,metrics"
STREAM_METHOD = "ModelStreamInfer"


def available() -> bool:
    try:
        import opentelemetry.instrumentation.fastapi  # noqa: F401
        import opentelemetry.instrumentation.grpc  # noqa: F401
        import opentelemetry.sdk.trace  # noqa: F401
    except ImportError:
        return False
    return True


def make_provider(settings, exporter: Any | None = None):
    """A tracer provider for the gateway: ``exporter``'s, or the one ``settings.otel_exporter``
    names (spans batched; a given exporter gets them one by one, as tests want)."""
    from opentelemetry.sdk.resources import Resource
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor, SimpleSpanProcessor

    provider = TracerProvider(resource=Resource.create({"service.name": settings.otel_service_name}))
    if exporter is not None:
        provider.add_span_processor(SimpleSpanProcessor(exporter))
        return provider
    if settings.otel_exporter == "otlp":
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

        exporter = OTLPSpanExporter(endpoint=settings.otel_endpoint.rstrip("/") + "/v1/traces")
    elif settings.otel_exporter == "console":
        from opentelemetry.sdk.trace.export import ConsoleSpanExporter

        exporter = ConsoleSpanExporter()
    else:
        raise ValueError(f"otel_exporter: none, otlp or console, got {settings.otel_exporter!r}")
    provider.add_span_processor(BatchSpanProcessor(exporter))
    return provider


def instrument_gateway(app, settings, tracer_provider: Any | None = None):
    """Traces for the gateway ``app`` and its gRPC streams to Triton; the provider, or None when
    traces are off. The gRPC instrumentation is process-wide (channels opened after this call)."""
    if tracer_provider is None and settings.otel_exporter == "none":
        return None
    if not available():
        raise RuntimeError(f"otel_exporter={settings.otel_exporter}: {EXTRA}")
    from opentelemetry.instrumentation.fastapi import FastAPIInstrumentor
    from opentelemetry.instrumentation.grpc import GrpcAioInstrumentorClient, filters

    provider = tracer_provider or make_provider(settings)
    FastAPIInstrumentor.instrument_app(app, tracer_provider=provider, excluded_urls=UNTRACED_PATHS)
    # one instrumentor per process: the last gateway's provider wins (health probes are not traced)
    grpc_client = GrpcAioInstrumentorClient(filter_=filters.method_name(STREAM_METHOD))
    if grpc_client.is_instrumented_by_opentelemetry:
        grpc_client.uninstrument()
    grpc_client.instrument(tracer_provider=provider)
    return provider


# -- the Triton orchestrator (disk_rollout) ----------------------------------------------------------
# The gateway sends its trace context with each rollout, as the request parameter TRACE_PARAMETER
# (W3C traceparent; besides the gRPC metadata that Triton's OpenTelemetry mode reads, which it did
# not always use for a stream in tests); a client that sends none still gets Triton's own context
# in OpenTelemetry mode (``request.trace().get_context()``). With DISK_OTEL_EXPORTER=otlp where
# Triton runs, the orchestrator exports a ``rollout`` span under that context and one span per BLS
# request (``mst``, ``trajdit``, ``visdit``) to DISK_OTEL_ENDPOINT: the whole rollout is one trace.
# Without the otel extra, or for a request without a trace context, nothing is recorded.

TRACE_PARAMETER = "traceparent"


def trace_parameters() -> dict:
    """The current trace context as rollout request parameters (empty when nothing is traced)."""
    try:
        from opentelemetry import trace
        from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator
    except ImportError:
        return {}
    if not trace.get_current_span().is_recording():
        return {}
    carrier: dict = {}
    TraceContextTextMapPropagator().inject(carrier)
    return {TRACE_PARAMETER: carrier["traceparent"]} if "traceparent" in carrier else {}


ORCHESTRATOR_SERVICE = "disk-rollout"
_orchestrator: dict[str, Any] = {"tracer": None, "failed": False}


def _orchestrator_tracer():
    if _orchestrator["tracer"] is None and not _orchestrator["failed"]:
        from .settings import get_settings

        if get_settings().otel_exporter != "otlp" or not available():
            _orchestrator["failed"] = True
            return None
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
        from opentelemetry.sdk.resources import Resource
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor

        endpoint = get_settings().otel_endpoint.rstrip("/") + "/v1/traces"
        provider = TracerProvider(resource=Resource.create({"service.name": ORCHESTRATOR_SERVICE}))
        provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter(endpoint=endpoint), schedule_delay_millis=1000))
        _orchestrator["tracer"] = provider.get_tracer("disk.triton")
    return _orchestrator["tracer"]


def _carrier(request) -> dict:
    """The trace context of a rollout request: the caller's (its TRACE_PARAMETER), else Triton's."""
    try:
        params = json.loads(request.parameters() or "{}")
        given = params.get(TRACE_PARAMETER) if isinstance(params, dict) else None
        if isinstance(given, str) and given:
            return {"traceparent": given}
        return json.loads(request.trace().get_context() or "{}")
    except (AttributeError, ValueError, TypeError):
        return {}


@contextlib.contextmanager
def rollout_span(request, request_id: str):
    """The span of one rollout in the orchestrator (``request``: its ``pb_utils`` request), under
    its trace context; nothing when it has none or traces are off."""
    carrier = _carrier(request)
    tracer = _orchestrator_tracer() if carrier.get("traceparent") else None
    if tracer is None:
        yield None
        return
    from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator

    parent = TraceContextTextMapPropagator().extract(carrier)
    with tracer.start_as_current_span("rollout", context=parent, attributes={"disk.request_id": request_id}) as span:
        yield span


def network_span(model: str):
    """A span for one BLS request to ``model`` inside the current rollout's span (if it has one)."""
    tracer = _orchestrator["tracer"]
    if tracer is None:
        return contextlib.nullcontext()
    from opentelemetry import trace

    if not trace.get_current_span().is_recording():
        return contextlib.nullcontext()
    return tracer.start_as_current_span(model)
