"""The standard OTEL_* variables (disk.tracing): they take effect where our DISK_OTEL_* settings
are left unset, and an explicitly set DISK_OTEL_* wins over them. Spans go to an OTLP receiver of
the test's, from the gateway itself (embedded analytic backend) or from a provider made here."""

import time

import httpx
import pytest

pytest.importorskip("opentelemetry.sdk.trace")
pytest.importorskip("opentelemetry.exporter.otlp.proto.http")
pytest.importorskip("opentelemetry.instrumentation.fastapi")

from disk import tracing  # noqa: E402
from disk.gateway.app import create_app  # noqa: E402
from gateway_server import Gateway, embedded_backend, settings  # noqa: E402
from otlp_receiver import OtlpReceiver  # noqa: E402

VARIABLES = (
    "OTEL_SERVICE_NAME",
    "OTEL_RESOURCE_ATTRIBUTES",
    "OTEL_TRACES_EXPORTER",
    "OTEL_EXPORTER_OTLP_ENDPOINT",
    "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT",
    "OTEL_TRACES_SAMPLER",
    "OTEL_TRACES_SAMPLER_ARG",
    "OTEL_BSP_SCHEDULE_DELAY",
    "DISK_OTEL_EXPORTER",
    "DISK_OTEL_ENDPOINT",
    "DISK_OTEL_SERVICE_NAME",
)


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    """Only what a test sets: none of these from the environment the tests run in."""
    for name in VARIABLES:
        monkeypatch.delenv(name, raising=False)


def wait_for(collector, pred, what, timeout=15):
    deadline = time.time() + timeout
    while not [s for s in collector.received() if pred(s)]:
        assert time.time() < deadline, f"{what}; received {collector.received()}"
        time.sleep(0.1)
    return [s for s in collector.received() if pred(s)]


def gateway_spans(monkeypatch, collector, env):
    """A gateway whose traces are configured by ``env`` alone serves one traced request; the
    spans of that request the collector received."""
    from opentelemetry.instrumentation.fastapi import FastAPIInstrumentor
    from opentelemetry.instrumentation.grpc import GrpcAioInstrumentorClient

    for k, v in {"OTEL_BSP_SCHEDULE_DELAY": "100", **env}.items():  # the SDK's batching, read by the SDK
        monkeypatch.setenv(k, v)
    s = settings()  # after the environment is set: the DISK_* ones are read here
    app = create_app(embedded_backend(s), s)
    try:
        with Gateway(app) as g:
            assert httpx.get(g.url + "/v1/camera", timeout=30).status_code == 200
            return wait_for(collector, lambda x: "/v1/camera" in x["name"], "no span of GET /v1/camera")
    finally:
        FastAPIInstrumentor.uninstrument_app(app)
        GrpcAioInstrumentorClient().uninstrument()


def test_otel_service_name_and_endpoint_take_effect(monkeypatch):
    with OtlpReceiver() as collector:
        env = {
            "OTEL_TRACES_EXPORTER": "otlp",
            "OTEL_EXPORTER_OTLP_ENDPOINT": collector.url,
            "OTEL_SERVICE_NAME": "from-otel-env",
        }
        spans = gateway_spans(monkeypatch, collector, env)
    assert {s["service"] for s in spans} == {"from-otel-env"}


def test_an_explicit_disk_service_name_wins_over_otel_service_name(monkeypatch):
    with OtlpReceiver() as collector:
        env = {
            "OTEL_TRACES_EXPORTER": "otlp",
            "OTEL_EXPORTER_OTLP_ENDPOINT": collector.url,
            "OTEL_SERVICE_NAME": "from-otel-env",
            "DISK_OTEL_SERVICE_NAME": "from-disk-env",
        }
        spans = gateway_spans(monkeypatch, collector, env)
    assert {s["service"] for s in spans} == {"from-disk-env"}


def one_span(monkeypatch, env, name="probe"):
    """A span through a provider made from ``env``, flushed."""
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    provider = tracing.make_provider(settings())
    try:
        with provider.get_tracer("test").start_as_current_span(name):
            pass
        assert provider.force_flush(10_000)
    finally:
        provider.shutdown()
    return provider


def test_endpoints_the_full_traces_url_and_an_explicit_disk_endpoint(monkeypatch):
    with OtlpReceiver() as ours, OtlpReceiver() as theirs:
        # OTEL_EXPORTER_OTLP_TRACES_ENDPOINT is the whole URL (nothing appended to it)
        one_span(
            monkeypatch,
            {"OTEL_TRACES_EXPORTER": "otlp", "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": theirs.url + "/v1/traces"},
            "full",
        )
        wait_for(theirs, lambda s: s["name"] == "full", "no span at OTEL_EXPORTER_OTLP_TRACES_ENDPOINT")
        # a DISK_OTEL_ENDPOINT that is set wins over both standard variables
        monkeypatch.setenv("OTEL_EXPORTER_OTLP_ENDPOINT", theirs.url)
        one_span(monkeypatch, {"DISK_OTEL_EXPORTER": "otlp", "DISK_OTEL_ENDPOINT": ours.url}, "disk")
        wait_for(ours, lambda s: s["name"] == "disk", "no span at DISK_OTEL_ENDPOINT")
        assert [s["name"] for s in theirs.received()] == ["full"]


def test_which_exporters_are_on(monkeypatch):
    assert tracing.traces_exporters(settings()) == []  # our default: none
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "console, otlp")
    assert tracing.traces_exporters(settings()) == ["console", "otlp"]
    assert tracing.traces_exporters(settings(otel_exporter="none")) == []  # an explicit DISK setting wins
    monkeypatch.setenv("DISK_OTEL_EXPORTER", "console")
    assert tracing.traces_exporters(settings()) == ["console"]
    monkeypatch.delenv("DISK_OTEL_EXPORTER")
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "none")
    s = settings()
    assert tracing.traces_exporters(s) == [] and tracing.instrument_gateway(object(), s) is None
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "zipkin")
    with pytest.raises(ValueError, match="OTEL_TRACES_EXPORTER: otlp, console or none.*'zipkin'"):
        tracing.traces_exporters(settings())


def test_the_sdk_reads_the_resource_attributes_and_the_sampler(monkeypatch):
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
    from opentelemetry.sdk.trace.sampling import ALWAYS_OFF

    # no variable: our defaults
    s = settings()
    assert tracing.otlp_traces_url(s) == "http://127.0.0.1:4318/v1/traces"
    assert (
        tracing.make_provider(s, exporter=InMemorySpanExporter()).resource.attributes["service.name"] == "disk-gateway"
    )
    assert tracing.service_resource(None, tracing.ORCHESTRATOR_SERVICE).attributes["service.name"] == "disk-rollout"
    # the standard ones: a service.name among the resource attributes counts too, for both services
    monkeypatch.setenv("OTEL_RESOURCE_ATTRIBUTES", "service.name=attr-named,deployment.environment=test")
    monkeypatch.setenv("OTEL_TRACES_SAMPLER", "always_off")
    monkeypatch.setenv("OTEL_EXPORTER_OTLP_ENDPOINT", "http://collector:4318")
    s = settings()
    provider = tracing.make_provider(s, exporter=InMemorySpanExporter())
    assert provider.resource.attributes["service.name"] == "attr-named"
    assert provider.resource.attributes["deployment.environment"] == "test"
    assert provider.sampler is ALWAYS_OFF
    assert tracing.otlp_traces_url(s) is None  # the exporter reads the variable itself
    orchestrator = tracing.service_resource(None, tracing.ORCHESTRATOR_SERVICE).attributes
    assert orchestrator["service.name"] == "attr-named" and orchestrator["deployment.environment"] == "test"
    # DISK_OTEL_SERVICE_NAME replaces only service.name
    monkeypatch.setenv("DISK_OTEL_SERVICE_NAME", "disk-named")
    attrs = tracing.make_provider(settings(), exporter=InMemorySpanExporter()).resource.attributes
    assert attrs["service.name"] == "disk-named" and attrs["deployment.environment"] == "test"
