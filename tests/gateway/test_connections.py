"""The gateway's connection limits over real loopback sockets (uvicorn as ``disk serve`` configures
it, embedded analytic engine): the header timeout (408), the header size limit (431, with the
process's memory flat under a 2 MB header line), the connection cap (503 at once, ``/healthz`` on
connections already open still answered), the keep-alive timeout, and ordinary requests and SSE
streams untouched by any of them. The hostile clients are raw sockets."""

import json
import socket
import time

import httpx
import pytest
import uvicorn

from disk.gateway import connections
from disk.gateway import server as gateway_server
from disk.gateway.app import create_app
from disk.gateway.connections import LimitedH11Protocol, ensure_descriptors
from disk.gateway.server import uvicorn_config
from gateway_server import Gateway, embedded_backend, settings
from sse import sse_events

HEADER_TIMEOUT_S = 1.0
KEEP_ALIVE_S = 1.0
SLACK_S = 1.5
HEALTHZ = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"


def serve(**limits):
    s = settings(header_timeout_s=HEADER_TIMEOUT_S, keep_alive_s=KEEP_ALIVE_S, **limits)
    return Gateway(create_app(embedded_backend(s), s), s)


@pytest.fixture(scope="module")
def gw():
    with serve() as g:
        yield g


def connect(g, timeout=HEADER_TIMEOUT_S + 5):
    c = socket.create_connection(("127.0.0.1", g.port))
    c.settimeout(timeout)
    return c


def read_to_close(c):
    """All a connection sends until its server closes it."""
    out = b""
    while chunk := c.recv(65536):
        out += chunk
    return out


def parse(raw):
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, body


def error_of(raw, status, kind):
    code, headers, body = parse(raw)
    assert code == status, raw[:300]
    assert headers["content-type"] == "application/json" and headers["connection"] == "close"
    error = json.loads(body)["error"]
    assert error["kind"] == kind, error
    return error["message"]


def open_connections(g):
    return len(g.server.server_state.connections)


def wait_for(condition, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def rss_mib():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS:"))


def test_disk_serve_runs_with_the_limits(monkeypatch):
    s = settings(header_timeout_s=3, max_header_bytes=4096, max_connections=7, keep_alive_s=2)
    config = uvicorn_config(None, s, port=1234)
    assert issubclass(config.http, LimitedH11Protocol) and config.http.limits.max_connections == 7
    assert (config.host, config.port, config.h11_max_incomplete_event_size) == (s.host, 1234, 4096)
    seen = []

    class Server:
        started = True

        def __init__(self, config):
            seen.append(config)

        def run(self):
            pass

    monkeypatch.setattr(uvicorn, "Server", Server)
    gateway_server.run(None, s)
    assert seen[0].http.limits.header_timeout_s == 3 and seen[0].port == s.port


@pytest.mark.parametrize("hard, want", [(4096, 1000 + connections.SPARE_DESCRIPTORS), (1100, 1100)])
def test_disk_serve_raises_its_open_files_limit_for_max_connections(monkeypatch, hard, want):
    limits = {"soft": 1024}
    monkeypatch.setattr(connections.resource, "getrlimit", lambda _: (limits["soft"], hard))
    monkeypatch.setattr(connections.resource, "setrlimit", lambda _, v: limits.update(soft=v[0]))
    assert ensure_descriptors(1000) == want == limits["soft"]


def test_a_silent_or_slow_request_head_is_answered_408(gw):
    t0 = time.monotonic()
    half, nothing, trickle = connect(gw), connect(gw), connect(gw)
    half.sendall(b"GET /heal")  # half a request line, then silence
    for byte in b"GET /healthz HTTP/1.1\r\n":  # a byte at a time: the time counts from the start
        trickle.sendall(bytes([byte]))
        time.sleep(0.06)
    for c in (half, nothing, trickle):
        message = error_of(read_to_close(c), 408, "header_timeout")
        assert "header_timeout_s=1 s" in message
        c.close()
    assert HEADER_TIMEOUT_S <= time.monotonic() - t0 < HEADER_TIMEOUT_S + SLACK_S
    assert httpx.get(gw.url + "/healthz", timeout=10).status_code == 200


def test_the_header_timer_stops_once_the_head_is_in(gw):
    # the body is not the header timer's (body_timeout_s): headers now, the body after the timeout
    body = json.dumps({"steps": 1, "stream": False}).encode()
    with connect(gw, timeout=30) as c:
        c.sendall(
            b"POST /v1/rollouts HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\nConnection: close\r\n\r\n" % len(body)
        )
        time.sleep(HEADER_TIMEOUT_S + 0.3)
        c.sendall(body)
        code, _, answer = parse(read_to_close(c))
    assert code == 200 and len(json.loads(answer)["steps"]) == 1


def test_a_header_over_max_header_bytes_is_answered_431_without_being_kept(gw):
    before = rss_mib()
    with connect(gw) as c:
        c.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
        chunk = b"a" * 65536
        for _ in range(32):  # 2 MB in one header line
            c.sendall(chunk)
        message = error_of(read_to_close(c), 431, "headers_too_large")
    assert "max_header_bytes=32768 bytes" in message
    assert rss_mib() - before < 8, (before, rss_mib())
    # a head just over the limit, sent whole (it may come in one read), and one just under it
    line = b"X-Pad: " + b"b" * (32 * 1024) + b"\r\n"
    with connect(gw) as c:
        c.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + line + b"\r\n")
        error_of(read_to_close(c), 431, "headers_too_large")
    r = httpx.get(gw.url + "/healthz", headers={"X-Pad": "b" * 30_000}, timeout=10)
    assert r.status_code == 200


def test_a_malformed_request_is_answered_400_json(gw):
    with connect(gw) as c:
        c.sendall(b"NOT AN HTTP REQUEST\r\n\r\n")
        assert "malformed HTTP/1.1 request" in error_of(read_to_close(c), 400, "bad_request")


def test_idle_keep_alive_connections_close_after_keep_alive_s(gw):
    with connect(gw) as idle, connect(gw) as half:
        for c in (idle, half):
            c.sendall(HEALTHZ)
        t0 = time.monotonic()
        time.sleep(0.3)
        assert b"200 OK" in idle.recv(65536) and b"200 OK" in half.recv(65536)
        half.sendall(b"GET /heal")  # the next request's head, begun and left: the header timeout's
        assert idle.recv(1) == b""  # closed by the server, without an answer
        assert KEEP_ALIVE_S - 0.2 <= time.monotonic() - t0 < KEEP_ALIVE_S + SLACK_S
        error_of(read_to_close(half), 408, "header_timeout")
    with httpx.Client(base_url=gw.url, timeout=10) as client:  # within keep_alive_s a connection is reused
        assert [client.get("/healthz").status_code for _ in range(3)] == [200] * 3
        assert open_connections(gw) >= 1


def test_past_max_connections_a_new_connection_gets_503(gw):
    with serve(max_connections=8) as g:
        held = [connect(g) for _ in range(8)]
        wait_for(lambda: open_connections(g) == 8)
        with connect(g) as extra:  # answered at once, before it sends anything, and closed
            message = error_of(read_to_close(extra), 503, "too_many_connections")
        assert "max_connections=8" in message
        held[0].sendall(HEALTHZ)  # a connection already open is served
        assert parse(held[0].recv(65536))[0] == 200
        held.pop().close()
        wait_for(lambda: open_connections(g) == 7)
        assert httpx.get(g.url + "/healthz", timeout=10).status_code == 200  # a freed place is taken
        for c in held:
            c.close()
        wait_for(lambda: open_connections(g) == 0)
        with httpx.Client(base_url=g.url, timeout=10) as client:
            assert client.get("/healthz").status_code == 200


@pytest.mark.slow
def test_requests_and_streams_still_work(gw):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 3, "seed": 2, "batch": 2}, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    assert [e for e, _ in sse_events(r.text)] == ["frame"] * 3 + ["summary"]
    # a stream read slowly, for longer than the header and keep-alive timeouts, is not cut
    with httpx.Client(timeout=60) as client:
        with client.stream("POST", gw.url + "/v1/rollouts", json={"steps": 4, "seed": 3}) as r:
            lines = r.iter_lines()
            text = next(lines) + "\n"
            time.sleep(HEADER_TIMEOUT_S + KEEP_ALIVE_S)
            text += "\n".join(lines)
        assert [e for e, _ in sse_events(text)] == ["frame"] * 4 + ["summary"]
        assert client.get(gw.url + "/healthz").status_code == 200
