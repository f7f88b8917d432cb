"""Traces (the otel extra): one rollout as one trace, from the gateway's HTTP request through its
gRPC stream (an in-memory exporter on the gateway side) to the orchestrator's rollout span and a
span per VisDiT / TrajDiT / MST evaluation (received by an OTLP collector of the test's, from a real
tritonserver in OpenTelemetry trace mode, whose own span names the request id); and Triton's trace
file (triton mode) naming the rollout's request id."""

import json
import time
from collections import Counter

import httpx
import pytest

pytest.importorskip("opentelemetry.sdk.trace")
pytest.importorskip("opentelemetry.instrumentation.fastapi")
pytest.importorskip("opentelemetry.instrumentation.grpc")
pytest.importorskip("pytriton")

from disk import logs  # noqa: E402
from disk.gateway.app import create_app  # noqa: E402
from disk.gateway.triton_backend import TritonBackend  # noqa: E402
from disk.triton.launcher import TritonServer, trace_args  # noqa: E402
from gateway_server import Gateway, settings  # noqa: E402
from log_lines import Lines  # noqa: E402
from otlp_receiver import OtlpReceiver  # noqa: E402

pytestmark = [pytest.mark.triton, pytest.mark.slow]

STREAM = "/inference.GRPCInferenceService/ModelStreamInfer"


def traced_gateway(triton):
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

    from disk import tracing

    s = settings(backend="triton", triton_urls=triton.grpc_url)
    exporter = InMemorySpanExporter()
    app = create_app(TritonBackend(s.triton_url_list), s, tracer_provider=tracing.make_provider(s, exporter))
    return app, exporter


def untrace(app):
    from opentelemetry.instrumentation.fastapi import FastAPIInstrumentor
    from opentelemetry.instrumentation.grpc import GrpcAioInstrumentorClient

    FastAPIInstrumentor.uninstrument_app(app)
    GrpcAioInstrumentorClient().uninstrument()


def hexid(n, width=16):
    return format(n, f"0{width}x")


def test_one_rollout_is_one_trace_from_the_http_request_to_the_visdit_evaluations(tmp_path):
    with OtlpReceiver() as collector:
        triton = TritonServer.on_free_ports(
            env={"DISK_MODEL": "analytic", "DISK_OTEL_EXPORTER": "otlp", "DISK_OTEL_ENDPOINT": collector.url},
            log_file=tmp_path / "triton.log",
            trace=trace_args("opentelemetry", otel_endpoint=collector.url))
        with triton.start(timeout=300):
            app, exporter = traced_gateway(triton)
            lines = Lines()
            logs.configure("info", "json", lines)
            try:
                with Gateway(app) as g:
                    assert httpx.get(g.url + "/healthz", timeout=10).status_code == 200  # not traced
                    r = httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "stream": False},
                                   headers={"X-Request-ID": "traced-1"}, timeout=120)
                    assert r.status_code == 200, r.text
                    steps = r.json()["steps"]
                    deadline = time.time() + 10
                    while not [s for s in exporter.get_finished_spans() if s.kind.name == "SERVER"]:
                        assert time.time() < deadline, "the request's span did not end"
                        time.sleep(0.1)
            finally:
                untrace(app)
                logs.configure("warning", "json")
            # the gateway: the HTTP request's span, and the gRPC stream's inside it
            spans = exporter.get_finished_spans()
            (server,) = [s for s in spans if s.kind.name == "SERVER"]
            assert server.attributes["http.route"] == "/v1/rollouts" and server.attributes["disk.request_id"] == "traced-1"
            (grpc_span,) = [s for s in spans if s.name == STREAM]
            assert grpc_span.kind.name == "CLIENT" and grpc_span.context.trace_id == server.context.trace_id
            by_id = {s.context.span_id: s for s in spans}
            parent, chain = grpc_span.parent, []
            while parent is not None:
                chain.append(parent.span_id)
                parent = by_id[parent.span_id].parent if parent.span_id in by_id else None
            assert server.context.span_id in chain
            assert not [s for s in spans if "healthz" in s.name or "readyz" in s.name]
            trace_id = hexid(server.context.trace_id, 32)
            # the request's log lines name its trace
            mine = lines.request_done("traced-1")
            assert {x["event"] for x in mine} >= {"rollout started", "rollout completed", "request"}
            assert {x.get("trace_id") for x in mine} == {trace_id}, mine

            # the orchestrator: under the gateway's request span, in the same trace; one BLS request
            # per branch and rollout step (triton_sampling per_branch, the default)
            vision = trajectory = len(steps)
            assert all(s["evaluations"]["vision"][0] > 1 for s in steps)  # several evaluations in each

            def ours():
                return [s for s in collector.received() if s["trace_id"] == trace_id]

            def triton_span():
                return [s for s in collector.received() if s["name"] == "disk_rollout"]

            deadline = time.time() + 60
            while (len([s for s in ours() if s["name"] == "visdit"]) < vision or not [s for s in ours() if s["name"] == "rollout"]
                   or not triton_span()):
                if time.time() > deadline:
                    seen = Counter((s["trace_id"] == trace_id, s["service"], s["name"]) for s in collector.received())
                    raise AssertionError(f"expected {vision} visdit spans and a rollout span in trace {trace_id} "
                                         f"(True: in it); received {sorted(seen.items())}")
                time.sleep(0.2)
        got = ours()
        by = {s["span_id"]: s for s in got}
        (rollout,) = [s for s in got if s["name"] == "rollout"]
        assert rollout["parent_span_id"] == hexid(server.context.span_id) and rollout["service"] == "disk-rollout"
        # Triton's own span of the request (OpenTelemetry mode) names the request id; it is in the
        # gateway's trace when Triton takes the context from the stream's gRPC metadata, which it
        # did not always do in these tests, so only its request id is checked
        (model,) = triton_span()
        assert model["service"] == "disk-triton" and model["attributes"]["triton.request_id"] == "traced-1"
        assert rollout["attributes"]["disk.request_id"] == "traced-1"
        # one span per BLS request: MST, TrajDiT and VisDiT once a rollout step
        names = [s["name"] for s in got if s["parent_span_id"] == rollout["span_id"]]
        assert names.count("visdit") == vision > 0 and names.count("trajdit") == trajectory > 0
        assert names.count("mst") >= 1 and set(names) == {"mst", "trajdit", "visdit"}
        assert all(by[s["parent_span_id"]]["name"] == "rollout" for s in got if s["name"] in ("mst", "trajdit", "visdit"))


def test_tritons_trace_file_names_the_rollouts_request_id(tmp_path):
    from disk_client.triton import stream_rollout

    trace_file = tmp_path / "trace.json"
    with TritonServer.on_free_ports(env={"DISK_MODEL": "analytic"}, log_file=tmp_path / "triton.log",
                                    trace=trace_args("triton", trace_file)).start(timeout=300) as triton:
        steps = list(stream_rollout(triton.grpc_url, {"steps": 1}, request_id="filed-1"))
        assert len(steps) == 1
        deadline = time.time() + 20
        while not list(tmp_path.glob("trace.json*")):
            assert time.time() < deadline, "no trace file"
            time.sleep(0.2)
    records = [r for f in sorted(tmp_path.glob("trace.json*")) for r in json.loads(f.read_text())]
    (head,) = [r for r in records if r.get("request_id") == "filed-1"]
    assert head["model_name"] == "disk_rollout"
    stamps = [t["name"] for r in records if r["id"] == head["id"] for t in r.get("timestamps", ())]
    assert {"REQUEST_START", "COMPUTE_START", "COMPUTE_END"} <= set(stamps), stamps
