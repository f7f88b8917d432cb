"""The HTTP gateway with the Triton backend over real HTTP: several real tritonservers, spreading,
failover, frozen and killed servers, discovery by a resolver and by DNS."""

import json
import os
import signal
import threading
import time

import httpx
import pytest

from disk.gateway.app import create_app
from disk.gateway.triton_backend import TritonBackend
from gateway_server import Gateway, decisions_of, embedded_run, free_port, gateway_metric, read_until_frames, settings
from prom import metric, metrics
from sse import Stream, strict_events

pytestmark = [pytest.mark.triton, pytest.mark.slow]


def triton_metric(server, name, **labels):
    return metric(metrics(server), name, **labels)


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
    wait_for(lambda: all(d - x >= w for d, x, w in zip(served(servers), before, want)), 10, f"rollouts not counted: {served(servers)} {before} {want}", every=0.1)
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
        # requests arriving together spread over both servers from the very first one; the
        # rollouts are long and their clients hold them open, so all four are in flight when
        # counted (short ones could end before the last one's first frame)
        before, hold = served(tritons), threading.Event()
        barrier = threading.Barrier(4)
        streams = [Stream(g.url, {"steps": 200, "seed": i}, barrier, hold) for i in range(4)]
        for st in streams:
            st.start()
        for st in streams:
            assert st.started.wait(60)
        try:
            assert sorted(backend.active.values()) == [2, 2], backend.active
            assert [triton_metric(x, "disk_active_rollouts") for x in tritons] == [2, 2]
        finally:
            hold.set()
        for st in streams:
            st.join(60)
            assert st.status == 200 and st.failure is None and st.text.count("event: frame") == 1, (st.status, st.failure)
        served_since(tritons, before, [2, 2])
        assert_idle(g, backend, tritons)
        # streams served side by side arrive whole
        before = served(tritons)
        streams = [Stream(g.url, {"steps": 6, "seed": i}) for i in range(4)]
        for st in streams:
            st.start()
        for st in streams:
            assert [e for e, _ in st.events()] == ["frame"] * 6 + ["summary"]
        wait_for(lambda: sum(served(tritons)) - sum(before) == 4, 10, "rollouts not counted")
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
        # (counted from before it starts: a short rollout may end before the pool changes)
        before = served(tritons)
        st = Stream(g.url, {"steps": 8})
        st.start()
        assert st.started.wait(60)
        (on,) = [u for u, n in backend.active.items() if n == 1]
        (off,) = [u for u in backend.urls if u != on]
        listed["now"] = [off]
        wait_for(lambda: backend.urls == [off], 5, "the server did not leave the pool")
        assert 'server="' + on + '"' not in httpx.get(g.url + "/metrics").text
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
    from disk.gateway.triton_backend import dns_resolver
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


