"""Test helpers for the HTTP gateway: a free port, a uvicorn server on it in a thread, and the embedded
analytic backend the gateway tests serve from (shared by the gateway, viewer, sessions, hostile-input,
Epona-serving and deployment tests)."""

import socket
import threading
import time

import httpx
import uvicorn

from disk.gateway.backends import EmbeddedBackend
from disk.models import load_world_model
from disk.service import RolloutService
from disk.settings import Settings
from prom import metric


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gateway:
    """A gateway app served by uvicorn on a free port for the duration of a ``with`` block."""

    def __init__(self, app):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.time() + 30
        while not self.server.started:
            assert time.time() < deadline, "gateway did not start"
            time.sleep(0.05)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(10)


def settings(**kw):
    return Settings(model="analytic", **kw)


def embedded_backend(s):
    return EmbeddedBackend(RolloutService(load_world_model("analytic").model, settings=s))


def read_until_frames(lines, n):
    """Read an SSE stream's lines until ``n`` frame events have arrived."""
    seen = 0
    for line in lines:
        if line == "event: frame":
            seen += 1
        if seen >= n and line.startswith("data:"):
            return


def gateway_metric(g, name, **labels):
    return metric(httpx.get(g.url + "/metrics", timeout=10).text, name, **labels)
