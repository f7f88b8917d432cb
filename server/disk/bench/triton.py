"""The Triton path against the embedded path, same seeds and settings (a section of ``make bench``).

- latency per rollout step (batch 1) for policies ``none`` and ``disk``: embedded engine in this
  process at 1 torch thread (the CPU configuration of each Triton model) and at the default thread
  count (the embedded path's default settings), and Triton (gRPC stream to ``disk_rollout``,
  networks by BLS; a rollout alone on the orchestrator computes with its ``threads_alone``, so the
  overheads are taken against the embedded row of that thread count);
- Triton's floor: BLS round trips from inside a stub to a trivial python model with our tensor
  sizes, beside the same requests to our ``trajdit`` / ``visdit`` (a bench-only repository: the
  model repository plus three generated models, in a temp dir);
- the serving overhead per network evaluation and per skipped step, and a projection at Epona's
  size from the per-call and per-byte costs;
- throughput in rollout steps per second with 1 and 4 concurrent rollouts;
- sizing: throughput and latency against concurrency for each network model under instance counts,
  queue delays and thread counts (our own client, perf_analyzer's concurrency method);
- the targets of issue 12 that this section measures, against their goals.

The section's markdown is :func:`disk.bench.triton_render.render`'s.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import torch

from disk_client.protocol import DiskConfig

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..world import scene_contexts
from .report import cpu_counters, steal_share
from .triton_sizing import (
    SHIPPED_VARIANT,
    choose,
    floor_repository,
    measure_floor,
    rollout_repository,
    run_sizing,
    threads_alone,
)

SECTION = "triton"
POLICIES = {"none": {"policy": "none"}, "disk": {}}
# the Triton paths measured, by the orchestrator's triton_sampling: "triton" is the default
TRITON_PATHS = {"triton": "per_branch", "triton (per evaluation)": "per_evaluation"}
PER_EVALUATION = "triton (per evaluation)"


def _embedded_steps(engine, model, cfg, seeds, steps, deadline: float = float("inf")):
    # the first step includes rendering and encoding the scene's context, as the Triton path's first
    # step does (the orchestrator prepares the rollout after the request arrives)
    t0 = time.perf_counter()
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    out = []
    for _ in range(steps):
        r = engine.step(state, cfg)
        t1 = time.perf_counter()
        out.append((t1 - t0, r))
        t0 = t1
        if time.perf_counter() > deadline:
            break
    return out


def _triton_steps(url, settings, seed, steps):
    from disk_client.triton import stream_rollout

    out = []
    t0 = time.perf_counter()
    for s in stream_rollout(url, {"steps": steps, "seed": seed, **settings}):
        t1 = time.perf_counter()
        out.append((t1 - t0, s))
        t0 = t1
    return out


def _throughput(fn, concurrency: int, steps: int) -> float:
    threads = [threading.Thread(target=fn, args=(i,)) for i in range(concurrency)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return concurrency * steps / (time.perf_counter() - t0)


@dataclass
class _Paths:
    """The paths a run measures: the embedded engine (its model and default torch threads) and the
    Triton servers' gRPC addresses, by path (once they are up)."""

    model: Any
    engine: RolloutEngine
    default_threads: int
    urls: dict[str, str] = field(default_factory=dict)


@dataclass
class _Sizes:
    """How much a run measures: the latency rows' seeds, steps and time budget per path, and the
    steps per rollout of the throughput cells."""

    seeds: Iterable[int]
    steps: int
    throughput_steps: int
    budget_s: float


def _warm_up(p: _Paths) -> None:
    """One rollout step of every path under every policy (the embedded one at 1 thread)."""
    torch.set_num_threads(1)
    for settings in POLICIES.values():
        for url in p.urls.values():
            _triton_steps(url, settings, 0, 1)
        _embedded_steps(p.engine, p.model, DiskConfig(**settings), [0], 1)
    torch.set_num_threads(p.default_threads)


def _latency_rows(p: _Paths, settings: dict, sizes: _Sizes) -> dict[str, list[Any]]:
    """Every path's timed steps under the policy of ``settings``, the seeds interleaved over the
    paths, each path within its own time budget."""
    cfg = DiskConfig(**settings)
    emb1, emb_default = "embedded (1 thread)", f"embedded ({p.default_threads} threads)"
    rows: dict[str, list[Any]] = {emb1: [], emb_default: [], **{path: [] for path in TRITON_PATHS}}

    def emb(path: str, seed: int) -> Any:
        # the path's own budget: the seconds it has taken so far (not the other paths')
        left = sizes.budget_s - sum(t for t, _ in rows[path])
        return _embedded_steps(p.engine, p.model, cfg, [seed], sizes.steps, time.perf_counter() + left)

    def tri(seed: int, url: str) -> Any:
        return _triton_steps(url, settings, seed, sizes.steps)

    paths: dict[str, tuple[int, Callable[[int], Any]]] = {
        emb1: (1, partial(emb, emb1)),
        emb_default: (p.default_threads, partial(emb, emb_default)),
        **{path: (p.default_threads, partial(tri, url=url)) for path, url in p.urls.items()},
    }
    for seed in sizes.seeds:  # interleaved
        for path, (threads, fn) in paths.items():
            # a path past its time budget takes no more seeds (a loaded machine can make
            # OpenMP's spinning threads 100x slower); the table says how many it took
            if rows[path] and sum(t for t, _ in rows[path]) > sizes.budget_s:
                continue
            torch.set_num_threads(threads)
            rows[path] += fn(seed)
        torch.set_num_threads(p.default_threads)
    return rows


def _throughputs(p: _Paths, steps: int) -> dict:
    """Rollout steps per second of every path under every policy, with 1 and 4 rollouts at a time."""
    out = {}
    for name, settings in POLICIES.items():
        cfg = DiskConfig(**settings)
        for path, url in p.urls.items():

            def remote(i, settings=settings, url=url):
                _triton_steps(url, settings, 100 + i, steps)

            out[(path, name, 1)] = _throughput(remote, 1, steps)
            out[(path, name, 4)] = _throughput(remote, 4, steps)
        # embedded at 1 thread (as each Triton model process): one rollout at a time, and four
        # rollouts as one batch of 4 in one engine
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        _embedded_steps(p.engine, p.model, cfg, [100], steps)
        out[("embedded (1 thread)", name, 1)] = steps / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        _embedded_steps(p.engine, p.model, cfg, [100, 101, 102, 103], steps)
        out[("embedded (1 thread, batch 4)", name, 4)] = 4 * steps / (time.perf_counter() - t0)
        torch.set_num_threads(p.default_threads)
    return out


def _measure_on_triton(res: dict, p: _Paths, sizes: _Sizes) -> None:
    """Up two Triton servers (one per Triton path) on the bench repository, and into ``res``:
    ``threads_alone``, Triton's floor, the latency rows and the throughputs."""
    from ..triton.launcher import TritonServer

    with tempfile.TemporaryDirectory(prefix="disk-bench-triton-") as tmp:
        repo = floor_repository(Path(tmp) / "repo", p.model)
        res["threads_alone"] = threads_alone(repo)
        # the default (a branch's whole sampling per request) and per-evaluation BLS, both up at once
        servers = {
            path: TritonServer.on_free_ports(
                model_repository=repo, env={"DISK_MODEL": "tiny", "DISK_TRITON_SAMPLING": sampling}
            )
            for path, sampling in TRITON_PATHS.items()
        }
        try:
            for server in servers.values():
                server.start(timeout=900)
            p.urls = {path: server.grpc_url for path, server in servers.items()}
            _warm_up(p)
            res["floor"] = measure_floor(p.urls["triton"], p.model)
            for name, settings in POLICIES.items():
                res["latency"][name] = _latency_rows(p, settings, sizes)
            res["throughput"].update(_throughputs(p, sizes.throughput_steps))
        finally:
            for server in servers.values():
                server.stop()
            torch.set_num_threads(p.default_threads)


def _size(res: dict, model, steps: int) -> None:
    """The sizing sweep and, where it chooses other than the shipped configuration, whole rollouts
    under both, into ``res``."""
    res["sizing"] = run_sizing(model)
    res["load"]["sizing"] = _load()
    picks = choose(res["sizing"])
    if any(v != SHIPPED_VARIANT for v in picks.values()):
        res["sizing_rollouts"] = rollout_sizing(picks, steps)
        res["load"]["sizing_rollouts"] = _load()


def run(seeds=tuple(range(6)), steps=3, throughput_steps=2, sizing: bool = True, budget_s: float = 60.0) -> dict:
    """The section's measurement: latency and throughput of the embedded and the Triton paths,
    Triton's floor and (with ``sizing``) the sizing sweep, with the load they ran under."""
    loaded = load_world_model("tiny")
    model = loaded.model
    engine = RolloutEngine(model)
    default_threads = torch.get_num_threads()
    # the Triton models load the tiny model the same way (the packaged checkpoint, or random weights without it)
    weights = "random weights" if loaded.random_weights else loaded.source
    res: dict = {"latency": {}, "throughput": {}, "threads": default_threads, "load": {}, "weights": weights}
    res["load"]["start"] = _load()
    counters = cpu_counters()
    sizes = _Sizes(seeds, steps, throughput_steps, budget_s)
    _measure_on_triton(res, _Paths(model, engine, default_threads), sizes)
    res["load"]["rollouts"] = _load()
    res["steal"] = steal_share(counters, cpu_counters())
    if sizing:
        _size(res, model, throughput_steps + 1)
    return res


def rollout_sizing(picks: dict[str, str], steps: int, concurrency=(1, 4), repeats: int = 2) -> dict:
    """Whole rollouts through ``disk_rollout``: the shipped configuration (every network model at
    :data:`SHIPPED_VARIANT`) against the sizing's choice per model, both servers up at once (idle
    model processes take no CPU) and their cells interleaved; rollout steps per second with
    ``concurrency`` rollouts of ``steps`` steps at a time, ``repeats`` cells each (the list)."""
    from ..triton.launcher import TritonServer

    configs = {"shipped": {}, "chosen": picks}
    out: dict = {}
    servers: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="disk-bench-sizing-rollouts-") as tmp:
        try:
            for name, variants in configs.items():
                repo = rollout_repository(Path(tmp) / name, variants)
                env = {"DISK_MODEL": "tiny"}
                servers[name] = TritonServer.on_free_ports(model_repository=repo, env=env).start(timeout=900)
            for server in servers.values():  # warm-up: every instance sees requests
                for settings in POLICIES.values():
                    _throughput(lambda i, u=server.grpc_url, s=settings: _triton_steps(u, s, i, 1), 4, 1)
            for policy, settings in POLICIES.items():
                for n in concurrency:
                    for _ in range(repeats):
                        for name, server in servers.items():

                            def remote(i, u=server.grpc_url, s=settings):
                                _triton_steps(u, s, 100 + i, steps)

                            out.setdefault((name, policy, n), []).append(_throughput(remote, n, steps))
        finally:
            for server in servers.values():
                server.stop()
    return out


def _load() -> str:
    """``uptime``'s load averages: the machine is shared, so every figure names the load it ran under."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"
