"""Session stores: in memory and in a real Redis (started on a free port); two gateways sharing Redis."""

import json
import time

import httpx
import pytest

from disk.sessions import MemorySessionStore, RedisSessionStore, SessionsUnavailable, open_session_store
from disk.settings import Settings
from disk_client.protocol import BranchSummary, SeedState
from redis_server import RedisServer


def state(rho):
    s = BranchSummary(compute=50, skip=50, compute_ratio=0.5, safety_ratio=rho)
    return [SeedState(trajectory=s, vision=s)]


def test_ttl_and_bound():
    now = [0.0]
    store = MemorySessionStore(ttl_s=10, max_sessions=2, clock=lambda: now[0])
    store.put("a", state(0.1))
    store.put("b", state(0.2))
    assert store.get("a")[0].beta == 0.1  # "a" is now the most recently used
    store.put("c", state(0.3))  # evicts "b", the least recently used
    assert store.get("b") is None and store.get("a") is not None and len(store) == 2
    now[0] = 10.5
    assert store.get("c") is None  # expired
    with pytest.raises(ValueError):
        MemorySessionStore(ttl_s=0)


def test_tenants_are_apart_and_bounded_each():
    store = MemorySessionStore(ttl_s=100, max_sessions=10, max_per_tenant=2)
    store.put("a", state(0.1), tenant="ka")
    assert store.get("a", tenant="kb") is None and store.get("a") is None  # another key, no key: not there
    store.put("a", state(0.2), tenant="kb")
    assert store.get("a", tenant="ka")[0].beta == 0.1 and store.get("a", tenant="kb")[0].beta == 0.2
    store.put("b", state(0.3), tenant="ka")
    store.put("c", state(0.4), tenant="ka")  # ka's third: its least recently used ("a") goes
    assert store.get("a", tenant="ka") is None and store.get("a", tenant="kb") is not None
    for i in range(5):  # without a tenant only max_sessions bounds them
        store.put(f"n{i}", state(0.5))
    assert all(store.get(f"n{i}") is not None for i in range(5)) and len(store) == 8
    for i in range(5, 12):
        store.put(f"n{i}", state(0.5))
    assert len(store) == 10 and store.get("a", tenant="kb") is None  # the global bound, LRU first


def test_session_url_setting():
    assert isinstance(open_session_store(""), MemorySessionStore)
    assert isinstance(open_session_store("redis://127.0.0.1:6379/0"), RedisSessionStore)  # opening does not connect
    with pytest.raises(ValueError, match="session_url: expected empty"):
        Settings(session_url="http://user:secret@example.org")
    with pytest.raises(ValueError) as e:
        Settings(session_url="mysql://user:secret@db")
    msg = e.value.errors()[0]["msg"]  # what `disk serve` prints
    assert "session_url" in msg and "secret" not in msg
    assert Settings(session_url=" redis://h:1/2 ").session_url == "redis://h:1/2"


@pytest.fixture(scope="module")
def redis_server():
    with RedisServer() as r:
        yield r


@pytest.mark.redis
def test_redis_store_ttl_bound_and_wire_model(redis_server):
    import redis

    one = RedisSessionStore(redis_server.url, ttl_s=1.0, max_sessions=2, namespace="t1")
    two = RedisSessionStore(redis_server.url, ttl_s=1.0, max_sessions=2, namespace="t1")  # another process
    assert one.available() and one.get("a") is None
    one.put("a", state(0.1))
    two.put("b", state(0.2))
    assert two.get("a")[0].beta == 0.1  # shared; "a" is now the most recently used
    time.sleep(0.01)
    one.put("c", state(0.3))  # the bound: evicts "b", the least recently used
    assert one.get("b") is None and two.get("a") is not None and two.get("c")[0].beta == 0.3 and len(one) == 2
    # the summaries are stored as the wire model (SeedState as JSON)
    raw = redis.Redis.from_url(redis_server.url).get("t1:{sessions}:s:c")
    assert [SeedState.model_validate(d) for d in json.loads(raw)] == state(0.3)
    # the TTL, from the last write, on Redis' own clock
    time.sleep(1.2)
    assert one.get("a") is None and one.get("c") is None and len(one) == 0
    # something that is not this store's summaries is ignored, not served
    redis.Redis.from_url(redis_server.url).set("t1:{sessions}:s:junk", b"{not json")
    assert one.get("junk") is None
    one.close()
    two.close()


@pytest.mark.redis
def test_redis_store_keeps_tenants_apart_and_bounds_each(redis_server):
    one = RedisSessionStore(redis_server.url, ttl_s=30, max_sessions=10, namespace="t2", max_per_tenant=2)
    one.put("a", state(0.1), tenant="ka")
    assert one.get("a", tenant="kb") is None and one.get("a") is None
    one.put("a", state(0.2), tenant="kb")
    assert one.get("a", tenant="ka")[0].beta == 0.1 and one.get("a", tenant="kb")[0].beta == 0.2
    time.sleep(0.01)
    one.put("b", state(0.3), tenant="ka")
    time.sleep(0.01)
    one.put("c", state(0.4), tenant="ka")
    assert one.get("a", tenant="ka") is None and one.get("b", tenant="ka") is not None
    assert one.get("a", tenant="kb") is not None and len(one) == 3
    for i in range(12):  # the global bound: the least recently used of all go, from their tenant too
        one.put(f"n{i}", state(0.5))
        time.sleep(0.002)
    assert len(one) == 10 and one.get("a", tenant="kb") is None
    import redis

    assert redis.Redis.from_url(redis_server.url).zcard("t2:{sessions}:t:kb") == 0
    one.close()


@pytest.mark.redis
def test_a_hung_redis_costs_session_requests_a_short_wait_and_the_others_nothing():
    """Redis stopped (SIGSTOP: connections open, nothing answers). Before: the store was called on
    the engine thread with a 2 s timeout and a retry, and a rollout without a session waited
    behind every session request (223 s instead of 5.4 s for 200 steps)."""
    import signal
    import threading

    from disk.gateway.app import create_app
    from gateway_server import Gateway, settings

    with RedisServer() as r:
        s = settings(session_url=r.url, session_timeout_s=0.5, session_breaker_s=2.0)
        from disk.gateway.server import build_backend

        backend, _, _ = build_backend(s)
        with Gateway(create_app(backend, s)) as g:
            session = {"steps": 2, "session_id": "drive", "stream": False}
            assert httpx.post(g.url + "/v1/rollouts", json=session, timeout=60).status_code == 200
            alone = time.monotonic()
            run(g, steps=20, seed=1)
            alone = time.monotonic() - alone
            r.process.send_signal(signal.SIGSTOP)
            try:
                answers, stop = [], threading.Event()

                def loop():
                    while not stop.is_set():
                        t0 = time.monotonic()
                        got = httpx.post(g.url + "/v1/rollouts", json=session, timeout=60)
                        answers.append((got.status_code, got.headers.get("retry-after"), time.monotonic() - t0))
                        time.sleep(0.05)

                threads = [threading.Thread(target=loop) for _ in range(2)]
                for t in threads:
                    t.start()
                time.sleep(0.3)
                beside = time.monotonic()
                run(g, steps=20, seed=1)  # no session: served as before
                beside = time.monotonic() - beside
                time.sleep(1.0)
                stop.set()
                for t in threads:
                    t.join(30)
            finally:
                r.process.send_signal(signal.SIGCONT)
        assert answers and all(status == 503 for status, _, _ in answers), answers
        # each waits session_timeout_s at most (then the breaker answers at once); before, two such
        # loops took 4 s a request each, one after the other
        assert max(sec for _, _, sec in answers) < 0.5 + 2.0, answers
        assert all(1 <= int(after) <= 2 for _, after, _ in answers)
        print(f"alone {alone:.2f} s, beside a hung store {beside:.2f} s, {len(answers)} session requests")
        # before: each session request held the engine thread 4 s (a 2 s timeout, one retry), so the
        # rollout beside waited 4 s for each of the dozens made meanwhile; now only the loops' own
        # CPU (on 2 cores) slows it
        assert beside < 3 * alone + 2.0, (alone, beside)


@pytest.mark.redis
def test_redis_unavailable_is_a_clear_error():
    gone = RedisServer()  # a free port with nothing on it
    store = RedisSessionStore(gone.url)
    assert not store.available()
    for call in (lambda: store.get("a"), lambda: store.put("a", state(0.1))):
        with pytest.raises(SessionsUnavailable, match=f"session store at {gone.url} cannot be reached"):
            call()


def installed_elsewhere():
    """Where the installed disk package lives when it is an editable install of another checkout
    (Triton's python stub imports that one, whatever PYTHONPATH says), else None."""
    import importlib.metadata
    from pathlib import Path
    from urllib.parse import urlparse

    try:
        info = json.loads(importlib.metadata.distribution("disk-serve").read_text("direct_url.json") or "{}")
    except importlib.metadata.PackageNotFoundError:
        return None
    if not info.get("dir_info", {}).get("editable"):
        return None
    where = Path(urlparse(info["url"]).path).resolve()
    return None if where == Path(__file__).resolve().parents[2] else where


def run(gw, **body):
    r = httpx.post(gw.url + "/v1/rollouts", json={"stream": False, **body}, timeout=60)
    assert r.status_code == 200, r.text
    # everything but the wall-clock timings: frames, poses, decisions, seeding, summaries
    return [{k: v for k, v in step.items() if k != "timings"} for step in r.json()["steps"]]


@pytest.mark.redis
def test_two_gateways_share_sessions_in_redis_and_redis_down_is_503_for_sessions_only():
    from disk.gateway.app import create_app
    from disk.gateway.backends import EmbeddedBackend
    from disk.models import load_world_model
    from disk.service import RolloutService
    from gateway_server import Gateway, embedded_backend, settings

    def gateway(s, store):
        svc = RolloutService(load_world_model("analytic").model, settings=s, sessions=store)
        return Gateway(create_app(EmbeddedBackend(svc), s))

    body = {"steps": 2, "seed": 3, "batch": 2, "scenario": "left_curve", "session_id": "drive-1"}
    # the reference: one gateway, the session in its memory
    s = settings()
    with Gateway(create_app(embedded_backend(s), s)) as ref:
        first_ref, second_ref = run(ref, **body), run(ref, **body)
    with RedisServer() as r:
        s = settings(session_url=r.url)
        stores = [open_session_store(r.url, breaker_s=1.0) for _ in range(2)]
        with gateway(s, stores[0]) as a, gateway(s, stores[1]) as b:
            first = run(a, **body)
            second = run(b, **body)  # the session continues on the other gateway
            assert first == first_ref and second == second_ref
            beta = first[-1]["beta"]
            assert second[0]["theta"] == [0.01 * (1 + x) for x in beta]  # seeded from the session
            other = run(b, **{**body, "session_id": "other"})[0]
            assert other["session_id"] == "other" and {**other, "session_id": "drive-1"} == first[0]  # starts unseeded
            ready = httpx.get(a.url + "/readyz").json()
            assert ready["sessions"] == {"store": "redis", "available": True}
            # Redis goes away: session requests get a clear 503, the others are served as before
            r.stop()
            down = httpx.post(a.url + "/v1/rollouts", json={**body, "stream": False}, timeout=60)
            assert down.status_code == 503 and down.headers["retry-after"] == "1", down.text  # the breaker's
            err = down.json()["error"]
            assert err["kind"] == "sessions" and "cannot be reached" in err["message"] and r.url in err["message"]
            streamed = httpx.post(b.url + "/v1/rollouts", json=body, timeout=60)
            assert streamed.status_code == 503 and streamed.json()["error"]["kind"] == "sessions"
            assert run(a, steps=1, seed=3)  # no session: unaffected
            assert httpx.get(a.url + "/readyz").status_code == 200
            assert httpx.get(a.url + "/readyz").json()["sessions"]["available"] is False
            assert 'disk_gateway_errors_total{kind="sessions"} 1.0' in httpx.get(a.url + "/metrics").text
            # Redis is back (empty: nothing persisted): sessions work again without a restart
            r.start()
            time.sleep(1.1)  # the breaker closes (session_breaker_s)
            assert run(a, **body) == first_ref
            assert run(b, **body) == second_ref


@pytest.mark.redis
@pytest.mark.triton
@pytest.mark.slow
def test_the_triton_orchestrator_keeps_its_sessions_in_redis(tmp_path):
    """``DISK_SESSION_URL`` reaches the ``disk_rollout`` model too: two Triton servers sharing Redis
    continue each other's sessions (requests that name a session and pass no summaries)."""
    pytest.importorskip("pytriton")
    import redis

    elsewhere = installed_elsewhere()
    if elsewhere:
        pytest.skip(f"Triton's python stub imports the installed disk package (editable at {elsewhere}), "
                    "not this checkout's")
    from disk.triton.launcher import TritonServer
    from disk_client.triton import RolloutError, stream_rollout

    with RedisServer() as r:
        env = {"DISK_MODEL": "analytic", "DISK_SESSION_URL": r.url, "DISK_SESSION_TTL_S": "60"}
        a = TritonServer.on_free_ports(env=env, log_file=tmp_path / "a.log")
        b = TritonServer.on_free_ports(env=env, log_file=tmp_path / "b.log")
        try:
            a.start(timeout=240)
            b.start(timeout=240)
            first = list(stream_rollout(a.grpc_url, {"steps": 2, "seed": 3, "session_id": "t-1"}, timeout=60))
            stored = redis.Redis.from_url(r.url).get("disk:{sessions}:s:t-1")
            assert [SeedState.model_validate(d) for d in json.loads(stored)] == \
                [SeedState.model_validate(d) for d in first[-1].event.seed_states]
            assert 0 < redis.Redis.from_url(r.url).pttl("disk:{sessions}:s:t-1") <= 60_000
            second = list(stream_rollout(b.grpc_url, {"steps": 1, "seed": 3, "session_id": "t-1"}, timeout=60))
            assert second[0].event.theta[0] == 0.01 * (1 + first[-1].event.beta[0])
            r.stop()
            with pytest.raises(RolloutError, match="session store .* cannot be reached"):
                list(stream_rollout(a.grpc_url, {"steps": 1, "session_id": "t-1"}, timeout=60))
            assert len(list(stream_rollout(a.grpc_url, {"steps": 1}, timeout=60))) == 1  # no session: served
        finally:
            a.stop()
            b.stop()


@pytest.mark.slow
def test_disk_serve_refuses_a_session_url_it_cannot_use():
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-m", "disk.cli", "serve", "--session-url", "mysql://u:secret@db/1"],
                         capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONPATH=f"{root / 'server'}:{root / 'client'}"))
    assert out.returncode == 2, out.stderr
    assert "--session-url" in out.stderr and "redis://host:port/db" in out.stderr and "secret" not in out.stderr
