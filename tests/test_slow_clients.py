"""Clients that read slowly or not at all (issue 29): the engine runs at most ``stream_buffer_steps``
ahead of a stream, a stream whose client takes nothing for ``send_timeout_s`` is closed with its
slot freed, and bodies are refused before they are read where the gateway can tell."""

import json
import socket
import threading
import time

import httpx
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
