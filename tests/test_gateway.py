"""The HTTP gateway over real HTTP (uvicorn on a free loopback port), with each backend."""

import base64
import io
import json
import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from disk.gateway.app import create_app
from disk.gateway.backends import EmbeddedBackend, TritonBackend
from disk.models import load_world_model
from disk.orchestration import RolloutEngine
from disk.schemas import DiskConfig
from disk.service import RolloutService
from disk.world import Scene, scene_contexts
from gateway_server import Gateway, embedded_backend, free_port, gateway_metric, read_until_frames, settings
from prom import metric, metrics
from sse import sse_blocks, sse_events


@pytest.fixture(scope="module")
def gw():
    s = settings(max_concurrency=8, max_body_bytes=2_000_000)
    with Gateway(create_app(embedded_backend(s), s)) as g:
        yield g


def decisions_of(results):
    return [{b: ["".join("C" if m else "S" for m in col) for col in r.records[b].decisions.T.tolist()]
             for b in ("trajectory", "vision")} for r in results]


def embedded_run(seed, batch, steps, config=DiskConfig()):
    model = load_world_model("analytic").model
    import torch

    seeds = [seed + b for b in range(batch)]
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    state = RolloutEngine(model).start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    return RolloutEngine(model).run(state, config, steps)


def test_sse_stream_frames_poses_summaries(gw):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 3, "seed": 4, "batch": 2, "trace": True}, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    events = sse_events(r.text)
    assert [e for e, _ in events] == ["frame"] * 3 + ["summary"]
    first = events[0][1]
    img = Image.open(io.BytesIO(base64.b64decode(first["frames"][1])))
    assert img.size == (128, 64)
    assert np.asarray(first["trajectory"]).shape == (2, 15, 3)
    assert set(first["seed_states"][0]) == {"trajectory", "vision"}
    assert [b["id"] for b in sse_blocks(r.text)[:3]] == ["0", "1", "2"]
    assert r.headers["cache-control"] == "no-cache" and r.headers["x-accel-buffering"] == "no"
    want = decisions_of(embedded_run(4, 2, 3))
    assert [d["decisions"] for _, d in events[:3]] == want
    assert events[-1][1]["steps"] == 3 and len(events[-1][1]["seed_states"]) == 2


def test_ndjson_and_single_json(gw):
    with httpx.stream("POST", gw.url + "/v1/rollouts", json={"steps": 2}, headers={"Accept": "application/x-ndjson"}, timeout=60) as r:
        lines = [json.loads(x) for x in r.iter_lines() if x]
    assert [x["event"] for x in lines] == ["frame", "frame", "summary"]
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 2, "stream": False}, timeout=60)
    doc = r.json()
    assert r.status_code == 200 and len(doc["steps"]) == 2 and doc["summary"]["steps"] == 2


def test_client_context(gw):
    frames, poses = Scene(7).context(index=9, frames=10)

    def b64(f):
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        return base64.b64encode(buf.getvalue()).decode()

    body = {"steps": 1, "seed": 7, "context": {"frames": [[b64(f) for f in frames]], "poses": [poses.tolist()]}, "stream": False}
    r = httpx.post(gw.url + "/v1/rollouts", json=body, timeout=60)
    assert r.status_code == 200
    assert r.json()["steps"][0]["decisions"] == decisions_of(embedded_run(7, 1, 1))[0]


@pytest.mark.parametrize(
    "body, status, needle",
    [
        ({"disk": {"theta": -1}}, 422, "theta"),
        ({"disk": {"policy": "fast"}}, 422, "policy"),
        ({"disk": {"diffusion_steps": 0}}, 422, "diffusion_steps"),
        ({"disk": {"max_skips": 1e9}}, 422, "max_skips"),
        ({"disk": {"eps": 2}}, 422, "eps"),
        ({"disk": {"gamma": -1}}, 422, "gamma"),
        ({"disk": {"lambda": -1}}, 422, "lambda"),
        ({"disk": {"gate": "x"}}, 422, "gate"),
        ({"disk": {"warp": 1}}, 422, "warp"),
        ({"steps": 0}, 422, "steps"),
        ({"steps": 10_000}, 422, "steps: must be <= 200"),
        ({"steps": "many"}, 422, "steps"),
        ({"batch": 100}, 422, "batch: must be <= 16"),
        ({"seed": -3}, 422, "seed"),
        ({"scenario": "moon"}, 422, "scenario"),
        ({"session_id": ""}, 422, "session_id"),
        ({"seed_states": [1]}, 422, "seed_states"),
        ({"context": {"frames": [["!!notbase64"] * 10], "poses": [[[1, 0, 0]] * 10]}}, 422, "context.frames[0][0]: not a base64 PNG"),
        ({"context": {"frames": [["aGVsbG8="] * 10], "poses": [[[1, 0, 0]] * 10]}}, 422, "not a base64 PNG"),
        ({"context": {"frames": [["x"] * 3], "poses": [[[1, 0, 0]] * 3]}}, 422, "expected 10 frames"),
        ({"extra": 1}, 422, "extra"),
        ({"disk": {"warmup": -1}}, 422, "warmup"),
        ({"disk": {"reuse": "cubic"}}, 422, "reuse"),
        ({"disk": {"uniform_steps": 101}}, 422, "disk.uniform_steps: must be <= diffusion_steps (100)"),
        ({"disk": {"theta": "small"}}, 422, "theta"),
        ({"start_step": -1}, 422, "start_step"),
        ({"scenario_seed": -1}, 422, "scenario_seed"),
        ({"trace_sample": 2, "batch": 2}, 422, "trace_sample: must be in [0, 1]"),
        ({"seed_states": [], "batch": 2}, 422, "seed_states: expected 2 entries"),
        ({"stream": "sometimes"}, 422, "stream"),
        ({"context": {"frames": [["x"] * 10], "poses": [[[1, 0, 0]] * 10] * 2}}, 422, "context.poses: expected 1 samples"),
        ({"context": {"frames": [["x"] * 10], "poses": [[[1, 0]] * 10]}}, 422, "context.poses"),
        ({"context": {"frames": [], "poses": []}}, 422, "context.frames"),
    ],
)
def test_bad_input_is_answered_4xx_naming_the_field(gw, body, status, needle):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, **body} if "steps" not in body else body, timeout=30)
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]["message"], r.text


def test_wrong_frame_size_broken_json_and_oversized_body(gw):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(buf, format="PNG")
    small = base64.b64encode(buf.getvalue()).decode()
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "context": {"frames": [[small] * 10], "poses": [[[1, 0, 0]] * 10]}})
    assert r.status_code == 422 and "expected 128x64 pixels, got 32x32" in r.text
    r = httpx.post(gw.url + "/v1/rollouts", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = httpx.post(gw.url + "/v1/rollouts", content=b"x" * 2_100_000, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "body: must be <= 2000000 bytes" in r.text

    def chunked():  # no Content-Length: the gateway stops reading at the limit
        for _ in range(100):
            yield b"x" * 100_000

    r = httpx.post(gw.url + "/v1/rollouts", content=chunked(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "body: must be <= 2000000 bytes" in r.text
    assert httpx.get(gw.url + "/healthz").json() == {"status": "ok"}
    assert httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60).status_code == 200


def test_health_ready_metrics_docs(gw):
    assert httpx.get(gw.url + "/readyz").json()["ready"] is True
    httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
    text = httpx.get(gw.url + "/metrics").text
    for name in ("disk_gateway_request_duration_seconds_count", "disk_gateway_time_to_first_frame_seconds_count",
                 "disk_gateway_frames_streamed_total", "disk_gateway_active_rollouts",
                 'disk_gateway_skip_ratio_count{branch="vision"}', 'disk_gateway_network_evaluations_total{branch="trajectory",decision="computed"}',
                 'disk_gateway_errors_total{kind="invalid"}'):
        assert name in text, name
    api = httpx.get(gw.url + "/openapi.json").json()
    from openapi_spec_validator import validate

    validate(api)  # a valid OpenAPI document, the hand-added rollout body and answers included
    body = api["paths"]["/v1/rollouts"]["post"]["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    schemas = api["components"]["schemas"]
    assert body == "#/components/schemas/RolloutBody" and {"steps", "disk", "context", "stream"} <= set(schemas["RolloutBody"]["properties"])
    assert schemas["DiskConfig"]["properties"]["theta"]["default"] == 0.01
    assert {"401", "413", "422", "429", "503"} <= set(api["paths"]["/v1/rollouts"]["post"]["responses"])
    assert httpx.get(gw.url + "/docs").status_code == 200
    listed = httpx.get(gw.url + "/v1/scenarios").json()
    assert "left_curve" in listed["scenarios"] and listed["splits"]["val"] == [1_000_000, 2_000_000]
    for name in listed["scenarios"]:  # every listed preset is accepted
        assert httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "scenario": name, "stream": False,
                                                         "disk": {"diffusion_steps": 4}}, timeout=60).status_code == 200


def test_api_keys():
    from disk.settings import key_digest

    s = settings(api_keys=f"k1,sha256:{key_digest('k2')}")  # a key may be configured by its digest only
    with pytest.raises(ValueError, match="64 hex digits"):
        settings(api_keys="sha256:abc")
    with Gateway(create_app(embedded_backend(s), s)) as g:
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}).status_code == 401
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}, headers={"Authorization": "Bearer nope"}).status_code == 401
        ok = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, headers={"Authorization": "Bearer k2"}, timeout=60)
        assert ok.status_code == 200
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, headers={"X-API-Key": "k1"}, timeout=60).status_code == 200


def test_concurrency_limit_answers_429_and_disconnect_cancels():
    s = settings(max_concurrency=1)
    backend = embedded_backend(s)
    calls = {"n": 0}
    net = backend.service.engine.networks
    original = net.condition

    async def counting(latents, poses):
        calls["n"] += 1
        time.sleep(0.05)  # slow enough to be cut off
        return await original(latents, poses)

    net.condition = counting
    with Gateway(create_app(backend, s)) as g:
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 200}, timeout=60) as r:
            it = r.iter_lines()
            while not next(it).startswith("data:"):
                pass
            busy = httpx.post(g.url + "/v1/rollouts", json={"steps": 1})
            assert busy.status_code == 429 and busy.headers["retry-after"] == "1"
        # the client went away after the first frame: the rollout stops within a step or two
        deadline = time.time() + 10
        while time.time() < deadline and "disk_gateway_active_rollouts 1.0" in httpx.get(g.url + "/metrics").text:
            time.sleep(0.1)
        n = calls["n"]
        time.sleep(1.0)
        assert calls["n"] == n < 20, calls
        assert "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60).status_code == 200
        # a client of a non-streamed rollout that gives up cancels it too
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(g.url + "/v1/rollouts", json={"steps": 200, "stream": False}, timeout=1.0)
        deadline = time.time() + 10
        while time.time() < deadline and "disk_gateway_active_rollouts 1.0" in httpx.get(g.url + "/metrics").text:
            time.sleep(0.1)
        n = calls["n"]
        time.sleep(1.0)
        assert calls["n"] == n and "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
        assert 'disk_gateway_errors_total{kind="disconnected"} 2.0' in httpx.get(g.url + "/metrics").text


def triton_metric(server, name, **labels):
    return metric(metrics(server), name, **labels)


def strict_json(text):
    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def strict_events(text):
    """The SSE events of a finished stream: each strict JSON (no NaN / Infinity), the frames' steps
    0, 1, ... in order, and one closing event (summary or error) with nothing after it."""
    events = sse_events(text, strict_json)
    kinds = [e for e, _ in events]
    assert kinds[-1] in ("summary", "error") and set(kinds[:-1]) <= {"frame"}, kinds
    assert [d["step"] for e, d in events if e == "frame"] == list(range(len(kinds) - 1)), kinds
    return events


class Stream(threading.Thread):
    """A streamed rollout read in a thread of its own; ``started`` is set at its first frame."""

    def __init__(self, url, body, barrier=None):
        super().__init__(daemon=True)
        self.url, self.body, self.barrier = url, body, barrier
        self.started = threading.Event()
        self.text, self.status, self.failure = None, None, None

    def run(self):
        try:
            if self.barrier is not None:
                self.barrier.wait(10)
            with httpx.stream("POST", self.url + "/v1/rollouts", json=self.body, timeout=60) as r:
                self.status, lines = r.status_code, []
                for line in r.iter_lines():
                    if line.startswith("data:") and lines and lines[-1] == "event: frame":
                        self.started.set()
                    lines.append(line)
                self.text = "\n".join(lines)
        except Exception as e:  # noqa: BLE001 - reported by events()
            self.failure = e
        finally:
            self.started.set()

    def events(self, timeout=60):
        self.join(timeout)
        assert not self.is_alive() and self.failure is None and self.status == 200, (self.status, self.failure)
        return strict_events(self.text)


def together(fn, n):
    """``fn()`` called ``n`` times at once (threads released by one barrier); the results in order."""
    barrier, out = threading.Barrier(n), [None] * n

    def one(i):
        barrier.wait(10)
        try:
            out[i] = fn()
        except Exception as e:  # noqa: BLE001
            out[i] = e

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return out


def wait_for(condition, timeout, what, every=0.05):
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, what
        time.sleep(every)
    return time.monotonic() - t0


def assert_idle(g, backend, servers):
    """Nothing left in flight: the gateway, its backend and every live Triton server at 0."""
    wait_for(lambda: gateway_metric(g, "disk_gateway_active_rollouts") == 0 and not any(backend.active.values())
             and all(triton_metric(x, "disk_active_rollouts") == 0 for x in servers if x.process is not None
                     and x.process.poll() is None), 10, "rollouts left in flight")


def served(servers):
    return [triton_metric(x, "disk_rollout_requests_total") for x in servers]


def served_since(servers, before, want):
    """Wait until each server has finished ``want`` more rollouts than ``before`` (its counter
    moves as a rollout ends), and no more."""
    wait_for(lambda: all(d - x >= w for d, x, w in zip(served(servers), before, want)), 10, "rollouts not counted", every=0.1)
    assert [d - x for d, x in zip(served(servers), before)] == want


@pytest.fixture(scope="module")
def tritons(tmp_path_factory):
    """Two analytic Triton servers, started together."""
    pytest.importorskip("pytriton")
    from disk.triton.launcher import TritonServer

    logs = tmp_path_factory.mktemp("triton")
    servers = [TritonServer.on_free_ports(env={"DISK_MODEL": "analytic"}, log_file=logs / f"{n}.log") for n in "ab"]
    threads = [threading.Thread(target=x.start, kwargs={"timeout": 240}) for x in servers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert all(x.ready() for x in servers), "a Triton server did not start"
        yield servers
    finally:
        for x in servers:
            x.stop()


def triton_gateway(servers, **kw):
    s = settings(backend="triton", triton_urls=",".join(x.grpc_url for x in servers), max_concurrency=16)
    backend = TritonBackend(s.triton_url_list, **kw)
    return Gateway(create_app(backend, s)), backend


def test_triton_backend_spreads_from_the_first_request_and_serves_like_the_engine(tritons):
    a, b = tritons
    g, backend = triton_gateway(tritons)
    with g:
        # requests arriving together spread over both servers from the very first one
        before = served(tritons)
        barrier = threading.Barrier(4)
        streams = [Stream(g.url, {"steps": 6, "seed": i}, barrier) for i in range(4)]
        for st in streams:
            st.start()
        for st in streams:
            assert st.started.wait(60)
        assert sorted(backend.active.values()) == [2, 2], backend.active
        assert [triton_metric(x, "disk_active_rollouts") for x in tritons] == [2, 2]
        for st in streams:
            assert [e for e, _ in st.events()] == ["frame"] * 6 + ["summary"]
        served_since(tritons, before, [2, 2])
        assert gateway_metric(g, "disk_gateway_backend_up", server=a.grpc_url) == 1
        assert gateway_metric(g, "disk_gateway_backend_up", server=b.grpc_url) == 1
        # the same decisions as the embedded engine
        events = strict_events(httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "seed": 4, "batch": 2}, timeout=60).text)
        assert [d["decisions"] for e, d in events if e == "frame"] == decisions_of(embedded_run(4, 2, 2))
        # a client that goes away cancels the rollout in Triton: it stops computing
        cancelled = sum(triton_metric(x, "disk_rollout_requests_total", outcome="cancelled") for x in tritons)
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 200, "batch": 4}, timeout=60) as r:
            read_until_frames(r.iter_lines(), 1)
        wait_for(lambda: sum(triton_metric(x, "disk_rollout_requests_total", outcome="cancelled") for x in tritons) > cancelled,
                 20, "Triton did not see the cancellation", every=0.1)
        steps = [triton_metric(x, "disk_rollout_steps_total") for x in tritons]
        assert_idle(g, backend, tritons)
        time.sleep(0.5)
        assert [triton_metric(x, "disk_rollout_steps_total") for x in tritons] == steps
        # sessions work across servers (idle servers take rollouts in turn): the gateway passes
        # the summaries along
        before = served(tritons)
        first = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "seed": 1, "session_id": "x", "stream": False}, timeout=60).json()
        second = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "seed": 1, "session_id": "x", "stream": False}, timeout=60)
        served_since(tritons, before, [1, 1])
        assert second.status_code == 200
        assert second.json()["steps"][0]["theta"][0] == 0.01 * (1 + first["steps"][0]["beta"][0])
        # a request the server refuses is the client's fault (422), not a failover
        bad = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "trace_sample": 3}, timeout=60)
        assert bad.status_code == 422 and bad.json()["error"]["message"].startswith("trace_sample"), bad.text
        assert_idle(g, backend, tritons)
        # a channel closed under its calls (their await raises CancelledError): an error event
        # naming the server for a stream, 502 for a non-streamed rollout, never a 500
        import asyncio

        def close_channel_under_the_rollout(frames):
            wait_for(lambda: gateway_metric(g, "disk_gateway_frames_streamed_total") > frames, 30, "no frame streamed")
            (url,) = [u for u, n in backend.active.items() if n]
            asyncio.run_coroutine_threadsafe(backend.servers[url].channel.client.close(), backend._loop).result(10)
            return url

        st = Stream(g.url, {"steps": 200})
        st.start()
        url = close_channel_under_the_rollout(gateway_metric(g, "disk_gateway_frames_streamed_total"))
        kind, err = st.events()[-1]
        assert kind == "error" and err["kind"] == "backend" and f"Triton at {url}" in err["message"], err
        whole, frames = {}, gateway_metric(g, "disk_gateway_frames_streamed_total")
        t = threading.Thread(target=lambda: whole.update(r=httpx.post(g.url + "/v1/rollouts", json={"steps": 200, "stream": False}, timeout=60)))
        t.start()
        url = close_channel_under_the_rollout(frames)
        t.join(60)
        assert whole["r"].status_code == 502 and f"Triton at {url}" in whole["r"].json()["error"]["message"], whole["r"].text
        assert gateway_metric(g, "disk_gateway_errors_total", kind="internal") == 0
        # new rollouts get fresh channels on both servers
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 2)
        assert [r.status_code for r in answers] == [200, 200], [r.text for r in answers]
        assert_idle(g, backend, tritons)


def test_a_frozen_triton_server_fails_its_stream_and_the_other_serves(tritons):
    g, backend = triton_gateway(tritons, step_timeout_s=3.0)
    with g:
        st = Stream(g.url, {"steps": 200, "batch": 2})
        st.start()
        assert st.started.wait(60)
        (frozen,) = [x for x in tritons if backend.active[x.grpc_url] == 1]
        (other,) = [x for x in tritons if x is not frozen]
        # the tritonserver process itself, not its process group (the python backend's model
        # processes keep running, as when the server process alone hangs)
        os.kill(frozen.process.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            # probes and new requests during the freeze: /readyz answers at once, new rollouts
            # are served by the other server (one that tried the frozen server first fails over)
            for _ in range(3):
                r = httpx.get(g.url + "/readyz", timeout=10)
                assert r.status_code == 200, r.text
            answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 3)
            assert [r.status_code for r in answers] == [200] * 3, answers
            wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=frozen.grpc_url) == 0, 5,
                     "the frozen server was not marked down")
            events = st.events()
            waited = time.monotonic() - t0
        finally:
            os.kill(frozen.process.pid, signal.SIGCONT)
        kind, err = events[-1]
        assert kind == "error" and err["kind"] == "backend", events[-1]
        assert f"Triton at {frozen.grpc_url}: no rollout step within 3 s" in err["message"], err
        assert err["steps_streamed"] == len(events) - 1 >= 1 and waited < 20
        assert gateway_metric(g, "disk_gateway_backend_up", server=other.grpc_url) == 1
        # thawed, it is found again and serves (and did not crash)
        wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=frozen.grpc_url) == 1, 5,
                 "the thawed server was not found up again")
        assert frozen.process.poll() is None
        before = served(tritons)
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 2)
        assert [r.status_code for r in answers] == [200, 200]
        served_since(tritons, before, [1, 1])
        assert_idle(g, backend, tritons)


def test_triton_servers_found_by_a_resolver_join_and_leave_the_pool(tritons):
    a, b = tritons
    listed = {"now": [a.grpc_url], "broken": False}

    def resolver():
        if listed["broken"]:
            raise OSError("DNS is down")
        return list(listed["now"])

    s = settings(backend="triton", max_concurrency=16)
    backend = TritonBackend([], resolver=resolver, resolve_interval_s=0.2)
    with Gateway(create_app(backend, s)) as g:
        wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=a.grpc_url) == 1, 5, "a not found")
        assert backend.urls == [a.grpc_url] and httpx.get(g.url + "/readyz").status_code == 200
        before = served(tritons)
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 2)
        assert [r.status_code for r in answers] == [200, 200]
        served_since(tritons, before, [2, 0])
        # b appears: it joins the pool and takes rollouts
        listed["now"] = [a.grpc_url, b.grpc_url]
        wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=b.grpc_url) == 1, 5, "b not found")
        before = served(tritons)
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 2)
        assert [r.status_code for r in answers] == [200, 200]
        served_since(tritons, before, [1, 1])
        # a resolver that fails keeps the pool as it is
        listed["broken"] = True
        time.sleep(0.6)
        assert sorted(backend.urls) == sorted([a.grpc_url, b.grpc_url])
        listed["broken"] = False
        # a leaves while a rollout runs on it: no new rollouts go there, the running one finishes
        st = Stream(g.url, {"steps": 8})
        st.start()
        assert st.started.wait(60)
        (on,) = [u for u, n in backend.active.items() if n == 1]
        (off,) = [u for u in backend.urls if u != on]
        listed["now"] = [off]
        wait_for(lambda: backend.urls == [off], 5, "the server did not leave the pool")
        assert 'server="' + on + '"' not in httpx.get(g.url + "/metrics").text
        before = served(tritons)
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 2)
        assert [r.status_code for r in answers] == [200, 200]
        assert [e for e, _ in st.events()] == ["frame"] * 8 + ["summary"]
        served_since(tritons, before, [1, 2] if on == a.grpc_url else [2, 1])  # the leaver's rollout, the new two
        assert_idle(g, backend, tritons)
        # an address where nothing listens, listed from the start of a burst: no 500, /readyz 200
        dead = f"127.0.0.1:{free_port()}"
        listed["now"] = [a.grpc_url, b.grpc_url, dead]
        wait_for(lambda: dead in backend.urls, 5, "the new address was not taken")
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 8)
        assert [r.status_code for r in answers] == [200] * 8, [getattr(r, "text", r) for r in answers]
        assert together(lambda: httpx.get(g.url + "/readyz", timeout=10).status_code, 6) == [200] * 6
        wait_for(lambda: backend.server_states()[dead] is False, 5, "the dead address was not marked down")
        # nothing listed: no server, 503
        listed["now"] = []
        wait_for(lambda: backend.urls == [], 5, "the pool did not empty")
        assert httpx.get(g.url + "/readyz").status_code == 503
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}, timeout=60).status_code == 503


def test_the_gateway_finds_triton_by_dns(tritons):
    from disk.gateway.backends import dns_resolver
    from disk.gateway.server import build_app

    a, _ = tritons
    with pytest.raises(ValueError, match="triton_dns: expected NAME:PORT"):
        settings(triton_dns="triton")
    with pytest.raises(ValueError, match="NAME:PORT"):
        dns_resolver("triton:http")
    import asyncio

    assert a.grpc_url in asyncio.run(dns_resolver(f"localhost:{a.grpc_port}")())
    s = settings(triton_dns=f"localhost:{a.grpc_port}", triton_dns_interval_s=0.5)
    assert s.resolved_backend == "triton"
    with Gateway(build_app(s)) as g:
        wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=a.grpc_url) == 1, 5, "not found by DNS")
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60).status_code == 200


def test_triton_servers_killed_mid_load_and_restarted(tritons):
    """Runs last of the Triton tests: it leaves one server dead."""
    a, b = tritons
    g, backend = triton_gateway(tritons)
    with g:
        streams = [Stream(g.url, {"steps": 25, "seed": i}) for i in range(4)]
        for st in streams:
            st.start()
        for st in streams:
            assert st.started.wait(60)
        assert sorted(backend.active.values()) == [2, 2], backend.active
        a.kill()
        # while a is dead: no 500, /readyz stays 200, new requests succeed on b
        answers = together(lambda: httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60), 8)
        assert [r.status_code for r in answers] == [200] * 8, [getattr(r, "text", r) for r in answers]
        ready = together(lambda: httpx.get(g.url + "/readyz", timeout=10).status_code, 6)
        assert ready == [200] * 6
        # the streams on a end with an error event naming it; the ones on b complete
        ends = sorted((st.events() for st in streams), key=lambda ev: ev[-1][0])
        assert [ev[-1][0] for ev in ends] == ["error", "error", "summary", "summary"]
        for ev in ends[:2]:
            assert ev[-1][1]["kind"] == "backend" and f"Triton at {a.grpc_url}" in ev[-1][1]["message"], ev[-1]
            assert ev[-1][1]["steps_streamed"] == len(ev) - 1 >= 1
        assert [len(ev) for ev in ends[2:]] == [26, 26]
        assert gateway_metric(g, "disk_gateway_backend_up", server=a.grpc_url) == 0
        assert gateway_metric(g, "disk_gateway_backend_up", server=b.grpc_url) == 1
        assert gateway_metric(g, "disk_gateway_errors_total", kind="midway") == 2
        assert gateway_metric(g, "disk_gateway_errors_total", kind="internal") == 0
        # both dead: 503 within seconds
        b.kill()
        t0 = time.monotonic()
        wait_for(lambda: httpx.get(g.url + "/readyz", timeout=10).status_code == 503, 5, "/readyz stayed 200")
        down = httpx.post(g.url + "/v1/rollouts", json={"steps": 1}, timeout=60)
        assert down.status_code == 503 and "no Triton server" in down.text and a.grpc_url in down.text and b.grpc_url in down.text
        assert time.monotonic() - t0 < 5
        assert_idle(g, backend, tritons)
        # a restarted server is used again within the stated time (probe interval + probe timeout,
        # 2 s by default; 5 s allowed): nothing but the monitor looks for it here
        a.start(timeout=240)
        recovered = wait_for(lambda: gateway_metric(g, "disk_gateway_backend_up", server=a.grpc_url) == 1, 5,
                             "the restarted server was not found within 5 s")
        print(f"restarted Triton server used again after {recovered:.2f} s")
        events = strict_events(httpx.post(g.url + "/v1/rollouts", json={"steps": 2}, timeout=60).text)
        assert [e for e, _ in events] == ["frame", "frame", "summary"]
        assert gateway_metric(g, "disk_gateway_errors_total", kind="internal") == 0
        assert_idle(g, backend, tritons)


def test_sync_and_async_clients(gw):
    import asyncio

    from disk_client.gateway import AsyncGatewayClient, GatewayClient, GatewayError

    with GatewayClient(gw.url) as c:
        steps = list(c.stream_rollout(steps=2, seed=3, batch=2))
        assert [s.step for s in steps] == [0, 1] and steps[0].frames.shape == (2, 64, 128, 3)
        assert steps[0].trajectory.shape == (2, 15, 3) and c.ready()
        whole = c.rollout(steps=1, seed=3)
        assert whole[0].event.decisions.vision[0] == steps[0].event.decisions.vision[0]
        with pytest.raises(GatewayError, match="theta"):
            list(c.stream_rollout(steps=1, disk={"theta": -1}))

    async def go():
        async with AsyncGatewayClient(gw.url) as c:
            got = [s async for s in c.stream_rollout(steps=2, seed=3)]
            assert [s.step for s in got] == [0, 1] and await c.ready()
            with pytest.raises(GatewayError, match="max_skips"):
                [s async for s in c.stream_rollout(steps=1, disk={"max_skips": -1})]
            return got

    got = asyncio.run(go())
    assert got[0].event.decisions.vision[0] == steps[0].event.decisions.vision[0]


def test_disk_client_cli_writes_the_same_files_as_disk_rollout(gw, tmp_path):
    from disk_client.cli import main

    out = tmp_path / "c"
    assert main(["rollout", "--url", gw.url, "--steps", "2", "--seed", "5", "--batch", "2", "--sample", "1",
                 "--theta", "0.02", "--out", str(out)]) == 0
    for name in ("poses.json", "summary.json", "trajectory.png", "skip_patterns/step_000.png", "frames/frame_001.png"):
        assert (out / name).exists(), name
    assert any((out / n).exists() for n in ("rollout.mp4", "rollout.gif"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["theta"] == 0.02 and summary["rollout_steps"] == 2
    with pytest.raises(SystemExit) as bad:  # refused by the wire model before anything is sent
        main(["rollout", "--url", gw.url, "--steps", "1", "--theta", "-1", "--out", str(tmp_path / "bad")])
    assert bad.value.code == 2
    assert main(["rollout", "--url", gw.url, "--steps", "1", "--scenario", "moon", "--out", str(tmp_path / "bad")]) == 1
    assert main(["rollout", "--url", gw.url, "--steps", "1", "--scenario", "braking", "--diffusion-steps", "5",
                 "--out", str(tmp_path / "braking"), "--no-video"]) == 0


def test_embedded_backend_runs_all_torch_work_on_one_engine_thread():
    """Model building, request preparation and every step on one thread (see EmbeddedBackend)."""
    s = settings()
    seen = set()

    def make():
        seen.add(threading.current_thread().name)
        return RolloutService(load_world_model("analytic").model, settings=s)

    backend = EmbeddedBackend.build(make)
    net = backend.service.engine.networks
    original_condition, original_prepare = net.condition, backend.service.prepare

    async def condition(latents, poses):
        seen.add(threading.current_thread().name)
        return await original_condition(latents, poses)

    def prepare(*a, **kw):
        seen.add(threading.current_thread().name)
        return original_prepare(*a, **kw)

    net.condition, backend.service.prepare = condition, prepare
    with Gateway(create_app(backend, s)) as g:
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "stream": False}, timeout=60).status_code == 200
    assert len(seen) == 1 and next(iter(seen)).startswith("disk-engine"), seen


def test_a_rollout_failing_midway_ends_the_stream_with_an_error_event():
    s = settings()
    backend = embedded_backend(s)
    net = backend.service.engine.networks
    original = net.condition
    calls = {"n": 0}

    async def failing(latents, poses):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("MST exploded")
        return await original(latents, poses)

    net.condition = failing
    with Gateway(create_app(backend, s)) as g:
        events = sse_events(httpx.post(g.url + "/v1/rollouts", json={"steps": 5}, timeout=60).text)
        assert [e for e, _ in events] == ["frame", "frame", "error"]
        assert events[-1][1]["kind"] == "internal" and "MST exploded" in events[-1][1]["message"]
        assert events[-1][1]["steps_streamed"] == 2
        calls["n"] = -100
        whole = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
        assert whole.status_code == 200  # still serving
        assert "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
