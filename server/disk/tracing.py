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

The standard ``OTEL_*`` variables, so that a deployment configured the OpenTelemetry way works
without our names. For each setting the precedence is: a ``DISK_*`` variable that was set (even to
its default value) wins; else the standard variable; else our default.

- ``DISK_OTEL_EXPORTER``, else ``OTEL_TRACES_EXPORTER`` (``otlp``, ``console``, ``none`` or a
  comma-separated list of them), else ``none``. The orchestrator exports only to OTLP.
- ``DISK_OTEL_ENDPOINT`` (the collector's base URL, ``/v1/traces`` appended), else
  ``OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`` (the whole traces URL) or ``OTEL_EXPORTER_OTLP_ENDPOINT``
  (a base URL), else ``http://127.0.0.1:4318``. The OTLP exporter reads the two standard ones itself
  (with ``OTEL_EXPORTER_OTLP_HEADERS``, ``..._TIMEOUT``, ``..._COMPRESSION``), so we pass no URL then.
- ``service.name``: ``DISK_OTEL_SERVICE_NAME``, else ``OTEL_SERVICE_NAME`` or a ``service.name`` in
  ``OTEL_RESOURCE_ATTRIBUTES``, else ``disk-gateway`` (the orchestrator: ``disk-rollout``; the
  DISK setting names the gateway only). The other ``OTEL_RESOURCE_ATTRIBUTES`` are always added.
- Left to the SDK entirely, since we never set them: ``OTEL_TRACES_SAMPLER`` and
  ``OTEL_TRACES_SAMPLER_ARG``, the batch processor's ``OTEL_BSP_*`` (the orchestrator flushes every
  second unless ``OTEL_BSP_SCHEDULE_DELAY`` says otherwise).

Only OTLP over HTTP (protobuf) is installed: ``OTEL_EXPORTER_OTLP_PROTOCOL`` is not read.
"""

from __future__ import annotations

import contextlib
import json
import os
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


EXPORTERS = ("otlp", "console")
# the standard variables the OTLP exporter reads itself when it is given no URL
OTLP_ENDPOINT_VARIABLES = ("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT", "OTEL_EXPORTER_OTLP_ENDPOINT")


def _set(settings, name: str) -> bool:
    """Whether the DISK_* setting ``name`` was given (environment or argument), not defaulted."""
    return name in getattr(settings, "model_fields_set", ())


def traces_exporters(settings) -> list[str]:
    """The span exporters that are on (empty: traces off): ``DISK_OTEL_EXPORTER`` when it was set,
    else ``OTEL_TRACES_EXPORTER``, else our default (none). The OpenTelemetry SDK leaves that
    variable to its auto-instrumentation, which the gateway does not use, so it is read here."""
    given = os.environ.get("OTEL_TRACES_EXPORTER", "").strip()
    if _set(settings, "otel_exporter") or not given:
        source, names = "otel_exporter", [settings.otel_exporter]
    else:
        source, names = "OTEL_TRACES_EXPORTER", [n.strip().lower() for n in given.split(",") if n.strip()]
    unknown = [n for n in names if n not in (*EXPORTERS, "none")]
    if unknown:
        raise ValueError(f"{source}: otlp, console or none (or a comma-separated list), got {unknown[0]!r}")
    return list(dict.fromkeys(n for n in names if n != "none"))


def otlp_traces_url(settings) -> str | None:
    """The URL to give the OTLP exporter: ``DISK_OTEL_ENDPOINT``'s traces URL when it was set or no
    standard endpoint variable is; None when one is, for the exporter reads it itself."""
    if not _set(settings, "otel_endpoint") and any(os.environ.get(v) for v in OTLP_ENDPOINT_VARIABLES):
        return None
    return settings.otel_endpoint.rstrip("/") + "/v1/traces"


def service_resource(name: str | None, default: str):
    """The resource of our spans: ``OTEL_RESOURCE_ATTRIBUTES`` (the SDK reads it), with
    ``service.name`` from ``name`` (an explicitly set DISK setting) if given, else from
    ``OTEL_SERVICE_NAME`` or those attributes, else ``default``."""
    from opentelemetry.sdk.resources import SERVICE_NAME, OTELResourceDetector, Resource

    if name is None and not OTELResourceDetector().detect().attributes.get(SERVICE_NAME):
        name = default
    return Resource.create({SERVICE_NAME: name} if name is not None else {})


def span_exporter(name: str, settings):
    if name == "otlp":
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

        return OTLPSpanExporter(endpoint=otlp_traces_url(settings))
    from opentelemetry.sdk.trace.export import ConsoleSpanExporter

    return ConsoleSpanExporter()


def make_provider(settings, exporter: Any | None = None):
    """A tracer provider for the gateway: ``exporter``'s, or those :func:`traces_exporters` names
    (spans batched; a given exporter gets them one by one, as tests want). The sampler is the
    SDK's choice: ``OTEL_TRACES_SAMPLER``, else every root span and the parent's decision below."""
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor, SimpleSpanProcessor

    name = settings.otel_service_name if _set(settings, "otel_service_name") else None
    provider = TracerProvider(resource=service_resource(name, settings.otel_service_name))
    if exporter is not None:
        provider.add_span_processor(SimpleSpanProcessor(exporter))
        return provider
    names = traces_exporters(settings)
    if not names:
        raise ValueError(
            "traces are off (DISK_OTEL_EXPORTER or OTEL_TRACES_EXPORTER none): a provider needs otlp or console"
        )
    for n in names:
        provider.add_span_processor(BatchSpanProcessor(span_exporter(n, settings)))
    return provider


def instrument_gateway(app, settings, tracer_provider: Any | None = None):
    """Traces for the gateway ``app`` and its gRPC streams to Triton; the provider, or None when
    traces are off. The gRPC instrumentation is process-wide (channels opened after this call)."""
    names = traces_exporters(settings) if tracer_provider is None else []
    if tracer_provider is None and not names:
        return None
    if not available():
        raise RuntimeError(f"traces ({','.join(names) or 'a tracer provider was given'}): {EXTRA}")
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
# in OpenTelemetry mode (``request.trace().get_context()``). With DISK_OTEL_EXPORTER=otlp (or
# OTEL_TRACES_EXPORTER=otlp) where Triton runs, the orchestrator exports a ``rollout`` span under
# that context and one span per BLS request (``mst``, ``trajdit``, ``visdit``) to DISK_OTEL_ENDPOINT
# (or the standard endpoint variables, see the module's docstring): the whole rollout is one trace.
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

        settings = get_settings()
        try:
            on = "otlp" in traces_exporters(settings) and available()
        except ValueError as e:  # a bad OTEL_TRACES_EXPORTER: the rollouts go on, untraced
            from .logs import get_logger

            get_logger("disk.tracing").warning("orchestrator traces off", error=str(e))
            on = False
        if not on:
            _orchestrator["failed"] = True
            return None
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor

        provider = TracerProvider(resource=service_resource(None, ORCHESTRATOR_SERVICE))
        # a rollout's spans reach the collector within a second (the SDK's default waits 5 s),
        # unless OTEL_BSP_SCHEDULE_DELAY says otherwise
        delay = None if os.environ.get("OTEL_BSP_SCHEDULE_DELAY") else 1000
        provider.add_span_processor(BatchSpanProcessor(span_exporter("otlp", settings), schedule_delay_millis=delay))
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
