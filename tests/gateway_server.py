"""Test helpers for the HTTP gateway: a free port, a uvicorn server on it in a thread, and the embedded
analytic backend the gateway tests serve from (shared by the gateway, viewer, sessions, hostile-input,
Epona-serving and deployment tests)."""

import socket
import threading
import time

import httpx
import uvicorn

from disk.gateway.backends import EmbeddedBackend
from disk.gateway.server import uvicorn_config
from disk.models import load_world_model
from disk.service import RolloutService
from disk.settings import Settings
from prom import metric


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gateway:
    """A gateway app served by uvicorn on a free port for the duration of a ``with`` block, as
    ``disk serve`` serves it (:func:`disk.gateway.server.uvicorn_config`, with the connection limits
    of ``settings``: by default those of the analytic model's settings)."""

    def __init__(self, app, settings: Settings | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        s = settings if settings is not None else Settings(model="analytic")
        self.server = uvicorn.Server(uvicorn_config(app, s, host="127.0.0.1", port=self.port, log_level="warning"))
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


def decisions_of(results):
    """Per rollout step and branch, each sample's C (computed) / S (skipped) string."""
    return [
        {
            b: ["".join("C" if m else "S" for m in col) for col in r.records[b].decisions.T.tolist()]
            for b in ("trajectory", "vision")
        }
        for r in results
    ]


def embedded_run(seed, batch, steps, config=None):
    """The same rollout in the embedded engine (the analytic model), for streams to equal."""
    import torch

    from disk.orchestration import RolloutEngine
    from disk.world import scene_contexts
    from disk_client.protocol import DiskConfig

    model = load_world_model("analytic").model
    config = config if config is not None else DiskConfig()

    seeds = [seed + b for b in range(batch)]
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    state = RolloutEngine(model).start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    return RolloutEngine(model).run(state, config, steps)
