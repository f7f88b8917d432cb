"""Continuous batching through Triton (issue 27): concurrent rollouts against the same rollouts served
one after another, and against the embedded batched engine, in one run.

``users`` clients each stream ``rollouts`` rollouts of ``steps`` steps back to back (a closed loop,
tiny model, one Triton server at its default configuration). Three ways:

- *Triton, concurrent*: the clients' rollouts run side by side; the branch models batch their
  samplings per diffusion step (:mod:`disk.triton.network_models`);
- *Triton, one after another*: the same clients, but a rollout starts only when the one before it
  ended (a lock on the client side): the wait counts into its latency, as it would in a queue;
- *embedded, batched*: the same clients on the gateway's embedded backend in this process
  (:class:`~disk.gateway.backends.EmbeddedBackend`, its Batcher).

Throughput: rollout steps completed per second of the cell. Latency per rollout step: a rollout's
time from its client's request to its last step, over its steps (so the wait for a turn counts).

``python -m disk.bench.triton_batching`` (``make bench`` runs it) writes its section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, cast

import numpy as np

SECTION = "triton-batching"
# the last commit before the branch models batched (issue 27): ``--against`` runs its Triton server beside
BEFORE_BATCHING = "4dbb5c8"
POLICIES = {"disk": {}, "none": {"policy": "none"}}
CONCURRENCY = (1, 2, 4, 8)
PATHS = ("triton, concurrent", "triton, one after another", "embedded, batched")
BEFORE = "triton before batching, concurrent"
# a Triton server of another checkout, started by that checkout's own launcher (its model repository and
# its packages), in a child process that prints the gRPC address and stops the server when stdin closes
_SERVE = """
import sys
from disk.triton.launcher import TritonServer
server = TritonServer.on_free_ports(env={"DISK_MODEL": "tiny"}).start(timeout=900)
print(server.grpc_url, flush=True)
sys.stdin.read()
server.stop()
"""


def closed_loop(run_one: Callable[[int], int], users: int, rollouts: int, serial: bool) -> dict:
    """``users`` threads each run ``rollouts`` rollouts (``run_one(seed)`` returns the steps it
    streamed); with ``serial`` one at a time (a lock, taken after the clock starts)."""
    lock = threading.Lock()  # one rollout at a time (serial)
    record = threading.Lock()
    per_step: list[float] = []
    steps_done = [0]
    errors: list[BaseException] = []
    start = threading.Barrier(users + 1)

    def user(i: int) -> None:
        start.wait()
        for r in range(rollouts):
            seed = 1000 * i + r
            t0 = time.perf_counter()
            try:
                if serial:
                    with lock:
                        n = run_one(seed)
                else:
                    n = run_one(seed)
            except BaseException as e:  # noqa: BLE001 - reported in the table
                errors.append(e)
                return
            dt = time.perf_counter() - t0
            with record:
                per_step.append(dt / n)
                steps_done[0] += n

    threads = [threading.Thread(target=user, args=(i,), daemon=True) for i in range(users)]
    for th in threads:
        th.start()
    start.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"{len(errors)} rollouts failed, the first: {errors[0]!r}")
    return {
        "throughput": steps_done[0] / wall,
        "p50": statistics.median(per_step),
        "p95": float(np.quantile(per_step, 0.95)),
        "wall": wall,
        "rollouts": len(per_step),
    }


def _embedded(steps: int) -> tuple[Callable[..., int], Callable[[], None]]:
    """``run_one(seed, settings)`` over one embedded batched backend (its own event loop thread), and
    its close; ``settings``: the rollout's DISK settings."""
    from disk_client.protocol import RolloutRequest

    from ..gateway.backends import EmbeddedBackend
    from ..models import load_world_model
    from ..orchestration.rollout import LocalNetworks
    from ..service import RolloutService

    def make():
        model = load_world_model("tiny").model
        return RolloutService(model, LocalNetworks(model))

    backend = EmbeddedBackend.build(make)
    loop = asyncio.new_event_loop()
    runner = threading.Thread(target=loop.run_forever, daemon=True)
    runner.start()

    async def one(seed: int, settings: dict) -> int:
        req = RolloutRequest.model_validate({"steps": steps, "seed": seed, "disk": settings})
        n = 0
        async for _ in backend.stream(req, None, None, threading.Event()):
            n += 1
        return n

    def run_one(seed: int, settings: dict) -> int:
        return asyncio.run_coroutine_threadsafe(one(seed, settings), loop).result()

    def close() -> None:
        loop.call_soon_threadsafe(loop.stop)
        runner.join(10)

    return run_one, close


@contextlib.contextmanager
def server_at(rev: str):
    """The gRPC address of a Triton server of this repository's commit ``rev`` (a git worktree of it in a
    temporary folder, its own launcher, model repository and packages)."""
    import subprocess
    import tempfile

    from ..triton.launcher import REPO_ROOT

    with tempfile.TemporaryDirectory(prefix="disk-bench-before-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(tree), rev], cwd=REPO_ROOT, check=True, capture_output=True
        )
        child = None
        try:
            env = {**os.environ, "PYTHONPATH": f"{tree / 'server'}{os.pathsep}{tree / 'client'}"}
            child = subprocess.Popen(
                [sys.executable, "-c", _SERVE],
                cwd=tree,
                env=env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
            url = cast(Any, child.stdout).readline().strip()
            if not url:
                raise RuntimeError(f"the Triton server of {rev} did not start")
            yield url
        finally:
            if child is not None:
                cast(Any, child.stdin).close()
                child.wait(120)
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO_ROOT, capture_output=True)


def run(
    steps: int = 2, rollouts: int = 2, concurrency=CONCURRENCY, policies=tuple(POLICIES), against: str | None = None
) -> dict:
    from disk_client.triton import stream_rollout

    from ..triton.launcher import TritonServer
    from .report import cpu_counters, steal_share

    res: dict = {
        "cells": {},
        "steps": steps,
        "rollouts": rollouts,
        "concurrency": list(concurrency),
        "against": against,
    }
    counters = cpu_counters()
    server = TritonServer.on_free_ports(env={"DISK_MODEL": "tiny"}).start(timeout=900)
    embedded, close = _embedded(steps)
    before = contextlib.ExitStack()
    try:
        before_url = before.enter_context(server_at(against)) if against else None
        for name in policies:
            settings = POLICIES[name]

            def triton_one(seed: int, settings=settings, url=server.grpc_url) -> int:
                return sum(1 for _ in stream_rollout(url, {"steps": steps, "seed": seed, **settings}))

            emb = partial(embedded, settings=settings)
            triton_one(0)  # warm-up of every path at this policy
            emb(0)
            if before_url:
                triton_one(0, url=before_url)
            for n in concurrency:  # interleaved: each concurrency's three paths back to back
                ways: dict[str, tuple[Callable[[int], int], bool]] = {
                    "triton, concurrent": (triton_one, False),
                    "triton, one after another": (triton_one, True),
                    "embedded, batched": (emb, False),
                }
                if before_url:
                    ways[BEFORE] = (partial(triton_one, url=before_url), False)
                for path, (fn, serial) in ways.items():
                    if serial and n == 1:
                        res["cells"][(name, path, n)] = res["cells"][(name, "triton, concurrent", n)]
                        continue
                    res["cells"][(name, path, n)] = closed_loop(fn, n, rollouts, serial)
    finally:
        before.close()
        close()
        server.stop()
    res["steal"] = steal_share(counters, cpu_counters())
    return res


def render(res: dict, meta: dict) -> str:
    from ..reporting import provenance
    from .report import fmt_steal

    cells = res["cells"]
    conc = res["concurrency"]
    lines = [
        f"<!-- bench:{SECTION}:start -->",
        "## Continuous batching through Triton (`make bench`: `python -m disk.bench.triton_batching`)",
        "",
        *provenance(meta["command"], meta),
        f"- steal: {fmt_steal(res.get('steal'))}",
        "",
        f"Tiny model, K = 100, one Triton server at the shipped default configuration (each network model one "
        f"instance at 1 torch thread; the orchestrator asks for 2 while it serves one rollout), the embedded "
        f"batched engine in the bench's process at its default threads. Each client streams {res['rollouts']} "
        f"rollouts of {res['steps']} steps back to back. Throughput: rollout steps completed per second; "
        "latency per rollout step: a rollout's time from its request to its last step over its steps (the wait "
        "for a turn included). Ratios against Triton one after another at the same concurrency.",
        "",
        "| policy | concurrent rollouts | path | rollout steps / s | p50 s / step | p95 s / step | throughput ratio | p50 ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in POLICIES:
        for n in conc:
            base = cells.get((name, "triton, one after another", n))
            if base is None:
                continue
            for path in (*PATHS, BEFORE):
                if (name, path, n) not in cells:
                    continue
                c = cells[(name, path, n)]
                lines.append(
                    f"| {name} | {n} | {path} | {c['throughput']:.2f} | {c['p50']:.3f} | {c['p95']:.3f} | "
                    f"{c['throughput'] / base['throughput']:.2f}x | {c['p50'] / base['p50']:.2f}x |"
                )
    if res.get("against"):
        lines += [
            "",
            f"*{BEFORE}*: the Triton server of commit {res['against']} (the last before the branch models batched: "
            "a branch model ran one rollout's sampling after another, concurrent rollouts overlapping only across "
            "the model processes), its own checkout in a git worktree, the same clients.",
        ]
    lines += ["", "Targets (issue 27, CPU, tiny, 4 concurrent rollouts through Triton):"]
    for name in POLICIES:
        c = cells.get((name, "triton, concurrent", 4))
        for base_path in ("triton, one after another", BEFORE):
            b = cells.get((name, base_path, 4))
            if c is None or b is None:
                continue
            tr, pr = c["throughput"] / b["throughput"], c["p50"] / b["p50"]
            lines.append(
                f"- `{name}`, against {base_path}: throughput {tr:.2f}x (target >= 1.6x: "
                f"{'met' if tr >= 1.6 else 'not met'}), p50 {pr:.2f}x (target <= 0.6x: {'met' if pr <= 0.6 else 'not met'})"
            )
        one, before1 = cells.get((name, "triton, concurrent", 1)), cells.get((name, BEFORE, 1))
        if one is not None and before1 is not None:
            r = one["p50"] / before1["p50"]
            lines.append(
                f"- `{name}`, 1 rollout alone against before batching: {r:.2f}x the time per step "
                f"(target: at most 5% slower: {'met' if r <= 1.05 else 'not met'})"
            )
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    from ..reporting import git_commit, machine, write_section

    p = argparse.ArgumentParser(prog="python -m disk.bench.triton_batching", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="BENCHMARKS.md")
    p.add_argument("--steps", type=int, default=2, help="rollout steps per rollout")
    p.add_argument("--rollouts", type=int, default=2, help="rollouts per client")
    p.add_argument("--concurrency", default=",".join(map(str, CONCURRENCY)), help="comma-separated client counts")
    p.add_argument("--policies", default=",".join(POLICIES), help=f"comma-separated, of {', '.join(POLICIES)}")
    p.add_argument(
        "--against",
        default=None,
        metavar="REV",
        help=f"also a Triton server of commit REV, concurrent (e.g. {BEFORE_BATCHING}: before the branch models batched)",
    )
    args = p.parse_args(argv)
    conc = tuple(int(c) for c in args.concurrency.split(","))
    policies = tuple(x for x in args.policies.split(",") if x)
    unknown = [x for x in policies if x not in POLICIES]
    if unknown:
        p.error(f"--policies: one of {', '.join(POLICIES)}, got {', '.join(unknown)}")
    res = run(args.steps, args.rollouts, conc, policies, args.against)
    meta = {
        "machine": machine(),
        "command": " ".join(["python -m disk.bench.triton_batching", *(sys.argv[1:] if argv is None else argv)]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": git_commit(),
    }
    text = render(res, meta)
    write_section(Path(args.out), text, SECTION, command=meta["command"])
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
