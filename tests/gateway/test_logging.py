"""Structured logs and the request id: the gateway's JSON log lines carry each request's
``X-Request-ID`` (echoed in the answer, generated when absent, 400 when malformed); a cancelled
rollout is logged and counted; over Triton, a failover is logged and counted, and the same request
id reaches Triton's rollout request (its log, forwarded by the launcher) and a stub's traceback is
visible in the forwarded log."""

import json
import re
import time
from concurrent import futures

import httpx
import pytest

from disk import logs
from disk.gateway.app import create_app
from gateway_server import Gateway, embedded_backend, gateway_metric, read_until_frames, settings
from log_lines import Lines


@pytest.fixture
def lines():
    out = Lines()
    logs.configure("info", "json", out)
    yield out
    logs.configure("warning", "json")  # back to stderr, quieter


@pytest.fixture(scope="module")
def gw():
    s = settings(max_concurrency=8)
    with Gateway(create_app(embedded_backend(s), s)) as g:
        yield g


def test_a_request_id_is_echoed_bound_into_the_log_lines_and_generated_when_absent(gw, lines):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 2, "stream": False}, headers={"X-Request-ID": "run-7.a:b_c"},
                   timeout=60)
    assert r.status_code == 200 and r.headers["x-request-id"] == "run-7.a:b_c"
    mine = lines.request_done("run-7.a:b_c")
    events = [x["event"] for x in mine]
    assert events == ["rollout started", "rollout completed", "request"], mine
    started, done, req = mine
    assert (started["steps"], started["batch"], started["logger"], started["level"]) == (2, 1, "disk.gateway", "info")
    assert done["steps_streamed"] == 2
    assert (req["method"], req["path"], req["status"]) == ("POST", "/v1/rollouts", 200)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+Z", req["time"])
    # none given: one is generated (and a streamed answer's lines carry it too)
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 1}, timeout=60)
    rid = r.headers["x-request-id"]
    assert r.status_code == 200 and re.fullmatch(r"[0-9a-f]{32}", rid)
    assert [x["event"] for x in lines.request_done(rid)] == ["rollout started", "rollout completed", "request"]
    # requests in flight together keep their own ids
    def post(i):
        return httpx.post(gw.url + "/v1/rollouts", json={"steps": 2, "seed": i}, headers={"X-Request-ID": f"together-{i}"},
                          timeout=60)

    with futures.ThreadPoolExecutor(3) as pool:
        answers = list(pool.map(post, range(3)))
    for i, a in enumerate(answers):
        assert a.headers["x-request-id"] == f"together-{i}"
        assert [x["event"] for x in lines.request_done(f"together-{i}")] == ["rollout started", "rollout completed", "request"]
    # every line is one JSON object, and none of the gateway's lines lacks a request id
    assert all(x.get("request_id") for x in lines.records() if x["logger"] == "disk.gateway")


@pytest.mark.parametrize("value, needle", [
    ("x" * 129, "must be <= 128 characters, got 129"),
    ("two words", "only letters, digits and . _ : -"),
    ("caf\u00e9", "only letters, digits and . _ : -"),
    ("", "must not be empty"),
])
def test_a_malformed_request_id_is_a_400_naming_the_header_and_its_limit(gw, lines, value, needle):
    before = gateway_metric(gw, "disk_gateway_errors_total", kind="invalid_header")
    for path, method in (("/v1/rollouts", "POST"), ("/healthz", "GET")):
        r = httpx.request(method, gw.url + path, json={"steps": 1}, headers={"X-Request-ID": value.encode()}, timeout=30)
        assert r.status_code == 400, r.text
        err = r.json()["error"]
        assert err["kind"] == "invalid_header" and err["message"].startswith("X-Request-ID: ") and needle in err["message"], err
        # the answer still names a (generated) id, and its log line says what was wrong
        (line,) = lines.request_done(r.headers["x-request-id"])
        assert line["status"] == 400 and needle in line["problem"]
    assert gateway_metric(gw, "disk_gateway_errors_total", kind="invalid_header") == before + 2
    assert not [x for x in lines.records() if x["event"] == "rollout started"]


def test_a_client_that_goes_away_is_logged_and_counted_as_a_cancellation(gw, lines):
    before = gateway_metric(gw, "disk_gateway_cancelled_rollouts_total")
    with httpx.stream("POST", gw.url + "/v1/rollouts", json={"steps": 200}, headers={"X-Request-ID": "leaves-early"},
                      timeout=60) as r:
        read_until_frames(r.iter_lines(), 1)

    def cancelled():
        return [x for x in lines.of("leaves-early") if x["event"] == "rollout cancelled"]

    deadline = time.time() + 20
    while not cancelled():
        assert time.time() < deadline, lines.of("leaves-early")
        time.sleep(0.1)
    assert 1 <= cancelled()[0]["steps_streamed"] < 200
    assert gateway_metric(gw, "disk_gateway_cancelled_rollouts_total") == before + 1


# -- over Triton -----------------------------------------------------------------------------------

class FlakyTriton:
    """A gRPC server that passes Triton's health probes and breaks every rollout stream with
    UNAVAILABLE (a server going away), recording the request ids it was sent."""

    def __init__(self):
        import grpc
        from tritonclient.grpc import service_pb2, service_pb2_grpc

        from disk.triton.launcher import free_port

        seen = self.request_ids = []

        class Servicer(service_pb2_grpc.GRPCInferenceServiceServicer):
            def ServerReady(self, request, context):
                return service_pb2.ServerReadyResponse(ready=True)

            def ModelReady(self, request, context):
                return service_pb2.ModelReadyResponse(ready=True)

            def ModelStreamInfer(self, request_iterator, context):
                seen.append(next(request_iterator).id)
                context.abort(grpc.StatusCode.UNAVAILABLE, "flaky: going away")

        self.port = free_port()
        self.url = f"127.0.0.1:{self.port}"
        self.server = grpc.server(futures.ThreadPoolExecutor(2))
        service_pb2_grpc.add_GRPCInferenceServiceServicer_to_server(Servicer(), self.server)
        self.server.add_insecure_port(self.url)

    def __enter__(self):
        self.server.start()
        return self

    def __exit__(self, *exc):
        self.server.stop(0)


@pytest.mark.triton
@pytest.mark.slow
def test_failover_is_logged_and_counted_and_the_request_id_reaches_the_orchestrators_log(tmp_path, lines):
    pytest.importorskip("pytriton")
    from disk.gateway.triton_backend import TritonBackend
    from disk.triton.launcher import TritonServer

    log_file = tmp_path / "triton.log"
    triton = TritonServer.on_free_ports(env={"DISK_MODEL": "analytic"}, log_file=log_file, log_verbose=1)
    with FlakyTriton() as flaky, triton.start(timeout=300):
        s = settings(backend="triton", triton_urls=f"{flaky.url},{triton.grpc_url}")
        backend = TritonBackend(s.triton_url_list)
        with Gateway(create_app(backend, s)) as g:
            # the first rollout goes to the first server (the flaky one), fails there before its
            # first frame and is served by the other
            r = httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "stream": False}, headers={"X-Request-ID": "over-1"},
                           timeout=120)
            assert r.status_code == 200, r.text
            assert r.headers["x-request-id"] == "over-1"
            assert flaky.request_ids == ["over-1"]
            mine = lines.of("over-1")
            (failover,) = [x for x in mine if x["event"].startswith("failover")]
            assert failover["server"] == flaky.url and failover["level"] == "warning"
            assert "UNAVAILABLE" in failover["error"] and "flaky: going away" in failover["error"]
            assert [x["event"] for x in mine if x["event"].startswith("rollout")] == ["rollout started", "rollout completed"]
            down = [x for x in lines.records() if x["event"] == "Triton server down" and x["server"] == flaky.url]
            assert down and "UNAVAILABLE" in down[0]["reason"]
            assert gateway_metric(g, "disk_gateway_failovers_total", server=flaky.url) == 1
            assert gateway_metric(g, "disk_gateway_failovers_total", server=triton.grpc_url) == 0
            assert gateway_metric(g, "disk_gateway_backend_state_changes_total", server=flaky.url, state="down") >= 1
            assert gateway_metric(g, "disk_gateway_backend_state_changes_total", server=triton.grpc_url, state="up") == 1
            # the health monitor's lines belong to no request
            assert not [x for x in lines.records() if x["event"] == "Triton server up" and "request_id" in x]
    # Triton's log (forwarded by the launcher, with --log-verbose 1) holds the orchestrator's own
    # JSON lines for the same request id
    text = log_file.read_text()
    ours = [json.loads(line) for line in text.splitlines() if line.startswith("{")]
    rollout = [x for x in ours if x.get("logger") == "disk.triton.rollout" and x.get("request_id") == "over-1"]
    assert [x["event"] for x in rollout] == ["rollout started", "rollout ok"], rollout
    assert rollout[0]["steps"] == 2 and rollout[1]["steps_done"] == 2
    assert "over-1" in text.replace(json.dumps(rollout[0]), "")  # Triton's own verbose lines name it too


@pytest.mark.triton
@pytest.mark.slow
def test_a_stubs_traceback_is_forwarded_to_stderr(tmp_path, capfd):
    pytest.importorskip("pytriton")
    from disk.triton.launcher import TritonServer

    model = tmp_path / "repo" / "broken"
    (model / "1").mkdir(parents=True)
    (model / "config.pbtxt").write_text('backend: "python"\nmax_batch_size: 0\n'
                                        'input [{ name: "X", data_type: TYPE_FP32, dims: [1] }]\n'
                                        'output [{ name: "Y", data_type: TYPE_FP32, dims: [1] }]\n')
    (model / "1" / "model.py").write_text("class TritonPythonModel:\n    def initialize(self, args):\n"
                                          "        raise ValueError('broken on purpose: 4c1d')\n")
    server = TritonServer.on_free_ports(model_repository=model.parent)  # no log file: to our stderr
    with pytest.raises(RuntimeError, match="exited with status"):
        server.start(timeout=300)
    err = capfd.readouterr().err
    # Triton prints a stub's exception with its frames ("At: .../model.py(3): initialize")
    assert "ValueError: broken on purpose: 4c1d" in err and "model.py(3): initialize" in err, err[-3000:]


def test_the_launchers_trace_flags_and_their_errors(tmp_path):
    from disk.triton.launcher import trace_args

    assert trace_args("off") == []
    flags = trace_args("triton", tmp_path / "t.json", rate=10)
    assert "--trace-config=mode=triton" in flags and "--trace-config=rate=10" in flags
    assert f"--trace-config=triton,file={tmp_path / 't.json'}" in flags
    flags = trace_args("opentelemetry", otel_endpoint="http://collector:4318/")
    assert "--trace-config=opentelemetry,url=http://collector:4318/v1/traces" in flags
    for kw, needle in (({"mode": "jaeger"}, "triton_trace: one of off, triton, opentelemetry"),
                       ({"mode": "triton"}, "triton_trace_file"), ({"mode": "opentelemetry"}, "otel_endpoint"),
                       ({"mode": "triton", "trace_file": "t", "rate": 0}, "triton_trace_rate")):
        with pytest.raises(ValueError, match=needle):
            trace_args(**kw)
