"""Clients that read slowly or not at all (issue 29): the engine runs at most ``stream_buffer_steps``
ahead of a stream, a stream whose client takes nothing for ``send_timeout_s`` is closed with its
slot freed, and bodies are refused before they are read where the gateway can tell."""

import json
import socket
import threading
import time

import httpx
import pytest
from gateway_server import Gateway, embedded_backend, gateway_metric, settings

from disk.gateway.app import create_app

LONG = json.dumps({"steps": 200, "batch": 8}).encode()


def stalled_client(url: str, body: bytes = LONG) -> socket.socket:
    """A client that sends a rollout request and never reads its answer (a small receive buffer)."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((host, int(port)))
    head = (
        f"POST /v1/rollouts HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    s.sendall(head.encode() + body)
    return s


def wait_for(check, timeout_s: float, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(every_s)
    return check()


@pytest.mark.slow
def test_a_client_that_never_reads_pauses_its_rollout_then_loses_its_slot():
    s = settings(max_concurrency=1, send_timeout_s=2.0, stream_buffer_steps=2)
    backend = embedded_backend(s)
    steps = {"n": 0}
    net = backend.service.engine.networks.inner  # the batching engine's wrapped networks
    original = net.decode

    async def counting(latents):
        steps["n"] += 1
        return await original(latents)

    net.decode = counting  # one decode per rollout step
    with Gateway(create_app(backend, s)) as g:
        client = stalled_client(g.url)
        try:
            # the socket buffers fill, then the engine runs at most stream_buffer_steps ahead and pauses
            assert wait_for(lambda: steps["n"] > 0, 30)
            paused_at = wait_for(lambda: (n := steps["n"], time.sleep(0.5), n == steps["n"] and n)[-1], 30)
            assert paused_at and paused_at < 200, steps  # it paused: it did not run the whole rollout
            # everyone else is refused while the stalled client holds the only slot
            assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}).status_code == 429
            # within send_timeout_s of the stall the stream is closed and its slot freed
            assert wait_for(lambda: gateway_metric(g, "disk_gateway_active_rollouts") == 0, 15), "slot not freed"
            assert gateway_metric(g, "disk_gateway_errors_total", kind="stalled") == 1
            n = steps["n"]
            time.sleep(0.5)
            assert steps["n"] == n, "the rollout of the closed stream still runs"
            ok = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
            assert ok.status_code == 200
        finally:
            client.close()


@pytest.mark.slow
def test_a_paused_rollout_holds_back_neither_the_batch_nor_its_own_steps():
    """Backpressure is not a timeout: a client that stops reading for a while gets every step once
    it reads again (its rollout paused, then resumed), and a rollout beside it runs to its end while
    it is paused."""
    s = settings(send_timeout_s=60.0, stream_buffer_steps=1)
    backend = embedded_backend(s)
    with Gateway(create_app(backend, s)) as g:
        slow = stalled_client(g.url, json.dumps({"steps": 24, "batch": 8}).encode())
        try:
            # its socket buffers fill and its rollout pauses in the batcher
            assert wait_for(lambda: any(r.paused for r in backend._executor._rollouts), 30), "it never paused"
            r = httpx.post(g.url + "/v1/rollouts", json={"steps": 10, "stream": False}, timeout=60)
            assert r.status_code == 200 and len(r.json()["steps"]) == 10
            slow.settimeout(30)
            raw = b""
            while b"event: summary" not in raw:
                chunk = slow.recv(1 << 16)
                assert chunk, "the slow client's stream ended early"
                raw += chunk
        finally:
            slow.close()
        assert raw.count(b"event: frame") == 24
        assert gateway_metric(g, "disk_gateway_errors_total", kind="stalled") == 0


def raw_request(url: str, head: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    s.sendall(head.encode())
    return s


def answer(s: socket.socket) -> tuple[int, dict, bytes]:
    """Status, headers and body of one HTTP/1.1 answer with a Content-Length."""
    raw = b""
    while b"\r\n\r\n" not in raw:
        chunk = s.recv(65536)
        assert chunk, raw
        raw += chunk
    head, body = raw.split(b"\r\n\r\n", 1)
    lines = head.decode().split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    want = int({k.lower(): v for k, v in headers.items()}.get("content-length", 0))
    while len(body) < want:
        body += s.recv(65536)
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


def post_head(url: str, length: int) -> str:
    host = url.removeprefix("http://")
    return f"POST /v1/rollouts HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n\r\n"


@pytest.mark.slow
def test_bodies_are_refused_before_they_are_read_and_read_within_bounds():
    s = settings(
        max_concurrency=1, body_timeout_s=1.0, max_body_bytes=1 << 20, max_body_bytes_in_flight=1 << 20,
        send_timeout_s=60.0,
    )
    with Gateway(create_app(embedded_backend(s), s)) as g:
        # a body that never comes: 408 within body_timeout_s, naming the setting
        t0 = time.monotonic()
        c = raw_request(g.url, post_head(g.url, 1000))
        status, _, body = answer(c)
        c.close()
        assert status == 408 and "body_timeout_s" in json.loads(body)["error"]["message"]
        assert time.monotonic() - t0 < 10
        # bodies being read count against max_body_bytes_in_flight: a second that would pass it is 503
        first = raw_request(g.url, post_head(g.url, 900_000) + "{" + " " * 700_000)
        time.sleep(0.5)  # its 700 kB are in the gateway now
        second = raw_request(g.url, post_head(g.url, 900_000) + "{" + " " * 400_000)
        status, headers, body = answer(second)
        second.close()
        assert status == 503 and "max_body_bytes_in_flight" in json.loads(body)["error"]["message"]
        assert "retry-after" in headers
        first.close()
        # with every slot taken a request is refused before its body is read: the 429 comes though
        # the body never does (a read would wait for body_timeout_s)
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 200}, timeout=60) as r:
            lines = r.iter_lines()
            while not next(lines).startswith("data:"):
                pass
            c = raw_request(g.url, post_head(g.url, 500_000))
            t0 = time.monotonic()
            status, headers, body = answer(c)
            c.close()
            assert status == 429 and time.monotonic() - t0 < 0.9, (status, body)
            assert 1 <= int(headers["retry-after"]) <= 60
        # and once the bodies in flight are done, the budget is whole again
        assert wait_for(lambda: gateway_metric(g, "disk_gateway_active_rollouts") == 0, 15)
        ok = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
        assert ok.status_code == 200


def test_retry_after_follows_the_pace_of_the_rollout_in_flight():
    """A rollout of slow steps (a network that sleeps 0.2 s a step) gives a Retry-After near its
    remaining time, not a constant."""
    s = settings(max_concurrency=1)
    backend = embedded_backend(s)
    net = backend.service.engine.networks.inner
    original = net.decode

    async def slow(latents):
        time.sleep(0.2)
        return await original(latents)

    net.decode = slow
    with Gateway(create_app(backend, s)) as g:
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 60}, timeout=60) as r:
            lines, frames = r.iter_lines(), 0  # kept open: a closed iterator closes the stream
            while frames < 5:
                frames += next(lines) == "event: frame"
            busy = httpx.post(g.url + "/v1/rollouts", json={"steps": 1})
        assert busy.status_code == 429
        # 55 steps left at >= 0.2 s a step: at least 11 s (the pace may be slower on a loaded machine)
        assert 8 <= int(busy.headers["retry-after"]) <= 60, busy.headers["retry-after"]


def test_per_key_concurrency():
    s = settings(api_keys="ka,kb", max_concurrency=4, max_concurrency_per_key=1)
    with Gateway(create_app(embedded_backend(s), s)) as g:
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 200}, headers={"X-API-Key": "ka"}, timeout=60) as r:
            lines = r.iter_lines()
            while not next(lines).startswith("data:"):
                pass
            again = httpx.post(g.url + "/v1/rollouts", json={"steps": 1}, headers={"X-API-Key": "ka"})
            assert again.status_code == 429
            assert "max_concurrency_per_key 1" in again.json()["error"]["message"]
            other = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, headers={"X-API-Key": "kb"}, timeout=60)
            assert other.status_code == 200
