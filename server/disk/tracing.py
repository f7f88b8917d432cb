"""Traces with OpenTelemetry (the optional ``otel`` extra: ``pip install 'disk-serve[otel]'``).

The gateway: a span per HTTP request (FastAPI instrumentation; not for ``/healthz``, ``/readyz``,
``/metrics``) and, inside it, a span per rollout's gRPC stream to Triton (``ModelStreamInfer``; gRPC
client instrumentation, which also sends the trace context to Triton in the call's metadata). On
with ``DISK_OTEL_EXPORTER`` (``otlp``: to ``DISK_OTEL_ENDPOINT``; ``console``), or with a tracer
provider of the caller's (tests: an in-memory exporter).

Triton: its own trace mode (:func:`disk.triton.launcher.trace_args`, ``disk triton`` with
``DISK_TRITON_TRACE``): a trace per request of ``disk_rollout`` and of each of its BLS requests to
``mst``, ``trajdit`` and ``visdit``, which the orchestrator makes children of the rollout's
(``trace=`` of ``pb_utils.InferenceRequest``) and gives the rollout's request id.
"""

from __future__ import annotations

from typing import Any, Optional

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


def make_provider(settings, exporter: Optional[Any] = None):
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


def instrument_gateway(app, settings, tracer_provider: Optional[Any] = None):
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

