"""``make loadtest``: start a local stack, run locust headless for a bounded time, write CSV and HTML
reports, and fail when the failure ratio or the p95 of a stream exceeds its bound.

    python loadtest/run.py [--backend embedded|triton] [--users 4] [--seconds 30] [--policy disk]
                           [--max-failure-ratio 0.01] [--max-p95-s 60] [--out out/loadtest]
    python loadtest/run.py --bench   # the table of BENCHMARKS.md: concurrencies x policies x backends
    python loadtest/run.py --bench-batching [--users 4] [--seconds 60]
        # the embedded engine serial (DISK_BATCHING=off) against batched (on), side by side in one run
"""

from __future__ import annotations

import argparse
import csv
import os
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "server"), str(ROOT / "client")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """A gateway (embedded engine, or over a local Triton) on free loopback ports."""

    def __init__(self, backend: str, model: str, env: dict | None = None):
        self.backend, self.model, self.extra_env = backend, model, dict(env or {})
        self.triton = None
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        env = dict(os.environ, DISK_MODEL=self.model, DISK_MAX_CONCURRENCY="64", PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}",
                   **self.extra_env)
        args = [sys.executable, "-m", "disk.cli", "serve", "--port", str(self.port), "--model", self.model]
        if self.backend == "triton":
            from disk.triton.launcher import TritonServer

            self.triton = TritonServer.on_free_ports(env={"DISK_MODEL": self.model}).start(timeout=180)
            args += ["--triton-url", self.triton.grpc_url]
        self.gateway = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        from disk_client.gateway import GatewayClient

        with GatewayClient(self.url, timeout=2) as client:
            if client.wait_ready(120, alive=lambda: self.gateway.poll() is None):
                return self
        self.__exit__()
        raise RuntimeError("the gateway did not become ready")

    def __exit__(self, *exc):
        self.gateway.terminate()
        try:
            self.gateway.wait(15)
        except subprocess.TimeoutExpired:
            self.gateway.kill()
        if self.triton is not None:
            self.triton.stop()


def run_locust(url: str, users: int, seconds: int, policy: str, steps: int, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    prefix = out / "stats"
    env = dict(os.environ, DISK_LT_POLICY=policy, DISK_LT_STEPS=str(steps))
    cmd = [sys.executable, "-m", "locust", "-f", str(ROOT / "loadtest" / "locustfile.py"), "--headless",
           "-u", str(users), "-r", str(users), "-t", f"{seconds}s", "--host", url, "--csv", str(prefix),
           "--html", str(out / "report.html"), "--only-summary", "--stop-timeout", "120"]
    subprocess.run(cmd, env=env, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds + 300)
    rows = {r["Name"]: r for r in csv.DictReader(open(f"{prefix}_stats.csv"))}
    whole, first = rows["whole stream"], rows["time to first frame"]
    n, fails = int(whole["Request Count"]), int(whole["Failure Count"])
    return {
        "users": users, "policy": policy, "streams": n, "failures": fails,
        "failure_ratio": fails / n if n else 1.0,
        "rollouts_per_s": n / seconds,
        "steps_per_s": (n - fails) * steps / seconds,
        "p50_s": float(whole["50%"]) / 1000, "p95_s": float(whole["95%"]) / 1000,
        "ttff_p50_s": float(first["50%"]) / 1000, "ttff_p95_s": float(first["95%"]) / 1000,
    }


def bench(args) -> int:
    results = []
    for backend in ("embedded", "triton"):
        with Stack(backend, args.model) as stack:
            for policy in ("none", "disk"):
                for users in (1, 4):
                    r = run_locust(stack.url, users, args.seconds, policy, args.steps, Path(args.out) / f"{backend}-{policy}-{users}")
                    r["backend"] = backend
                    results.append(r)
                    print(r, flush=True)
    lines = [
        "<!-- bench:loadtest:start -->",
        "## Load test through the gateway (`python loadtest/run.py --bench`)",
        "",
        f"locust, headless, {args.seconds} s per cell, rollouts of {args.steps} steps, model {args.model} "
        f"(packaged weights if present), K = 100, on the project's 2-core CPU machine; the gateway and, for the "
        "Triton backend, the Triton server run on the same machine as locust.",
        "",
        "| backend | policy | concurrent users | rollouts / s | rollout steps / s | p50 stream [s] | p95 stream [s] | p50 first frame [s] | p95 first frame [s] | failures |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(f"| {r['backend']} | {r['policy']} | {r['users']} | {r['rollouts_per_s']:.2f} | {r['steps_per_s']:.2f} | "
                     f"{r['p50_s']:.2f} | {r['p95_s']:.2f} | {r['ttff_p50_s']:.2f} | {r['ttff_p95_s']:.2f} | {r['failures']}/{r['streams']} |")
    lines += [
        "",
        "The embedded backend runs every torch call on one engine thread, and concurrent rollouts take turns "
        "on it step by step: so 4 users share one engine (their streams take ~4x as long) and gain only what "
        "the gaps between steps leave. With the steps on pool threads instead, each step ran ~2x slower than "
        "in `make bench` (measured: 2.4 s against 1.05 s per `none` step; it fits libgomp throttling its spin-waits once two threads own OpenMP teams on 2 cores, as with OMP_WAIT_POLICY=PASSIVE every step is that slow). "
        "The Triton models run one torch thread each (configs/cpu.pbtxt), so Triton's rollouts overlap in "
        "its model processes. Cells with few streams (the failures column counts them) give coarse percentiles.",
        "",
        "<!-- bench:loadtest:end -->",
        "",
    ]
    from disk.bench.report import write_section

    write_section(ROOT / "BENCHMARKS.md", "\n".join(lines), "loadtest")
    return 0


def load() -> str:
    """The machine's load averages (1, 5, 15 min), for the record."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


BATCHING_TARGETS = {"throughput": 1.4, "p95": 0.6}  # issue 12: batched against serial, 4 users


def bench_batching(args) -> int:
    """The embedded engine serial (``DISK_BATCHING=off``, rollouts take turns step by step) against
    batched (``on``), each policy with ``--users`` concurrent users, in one run; the result goes to
    its own section of BENCHMARKS.md."""
    results = []
    for mode in ("off", "on"):
        with Stack("embedded", args.model, env={"DISK_BATCHING": mode}) as stack:
            for policy in ("disk", "none"):
                before = load()
                r = run_locust(stack.url, args.users, args.seconds, policy, args.steps,
                               Path(args.out) / f"batching-{mode}-{policy}")
                r.update(mode=mode, load=f"{before} before, {load()} after")
                results.append(r)
                print(r, flush=True)
    by = {(r["mode"], r["policy"]): r for r in results}
    lines = [
        "<!-- bench:loadtest-batching:start -->",
        "## Continuous batching in the embedded engine (`python loadtest/run.py --bench-batching`)",
        "",
        f"The gateway's embedded backend with `DISK_BATCHING=off` (the serial engine: concurrent rollouts take "
        f"turns on the engine thread step by step) and `on` (they advance together, one network call per "
        f"diffusion step for all of them), side by side in one run: locust, headless, {args.users} concurrent "
        f"users, {args.seconds} s per cell, rollouts of {args.steps} steps, model {args.model}, K = 100, torch's "
        "default thread count on the engine thread in both modes, on the project's 2-core CPU machine shared with "
        "other work (load averages 1 / 5 / 15 min in the table; locust runs on the same machine).",
        "",
        "| batching | policy | users | rollouts | rollout steps / s | p50 stream [s] | p95 stream [s] | p95 first frame [s] | failures | load |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(f"| {r['mode']} | {r['policy']} | {r['users']} | {r['streams']} | {r['steps_per_s']:.2f} | "
                     f"{r['p50_s']:.2f} | {r['p95_s']:.2f} | {r['ttff_p95_s']:.2f} | {r['failures']}/{r['streams']} | {r['load']} |")
    lines += ["", "Batched against serial (targets of issue 12: throughput >= "
              f"{BATCHING_TARGETS['throughput']}x, p95 stream time <= {BATCHING_TARGETS['p95']}x):", ""]
    ok = True
    for policy in ("disk", "none"):
        off, on = by[("off", policy)], by[("on", policy)]
        tput = on["steps_per_s"] / off["steps_per_s"] if off["steps_per_s"] else float("nan")
        p95 = on["p95_s"] / off["p95_s"] if off["p95_s"] else float("nan")
        met_t, met_p = tput >= BATCHING_TARGETS["throughput"], p95 <= BATCHING_TARGETS["p95"]
        ok &= met_t and met_p
        lines.append(f"- policy `{policy}`: throughput {tput:.2f}x ({'met' if met_t else 'NOT met'}), "
                     f"p95 stream time {p95:.2f}x ({'met' if met_p else 'NOT met'})")
    lines += ["", "<!-- bench:loadtest-batching:end -->", ""]
    from disk.bench.report import write_section

    write_section(ROOT / "BENCHMARKS.md", "\n".join(lines), "loadtest-batching")
    print("\n".join(lines))
    return 0 if ok else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", choices=["embedded", "triton"], default="embedded")
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--users", type=int, default=None, help="concurrent users (2; --bench-batching: 4)")
    p.add_argument("--seconds", type=int, default=None, help="seconds per cell (20; --bench-batching: 60)")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--policy", default="disk")
    p.add_argument("--max-failure-ratio", type=float, default=0.01)
    p.add_argument("--max-p95-s", type=float, default=60.0)
    p.add_argument("--out", default=str(ROOT / "out" / "loadtest"))
    p.add_argument("--bench", action="store_true")
    p.add_argument("--bench-batching", action="store_true",
                   help="embedded engine, DISK_BATCHING off against on, side by side (its BENCHMARKS.md section)")
    a = p.parse_args(argv)
    a.users = a.users or (4 if a.bench_batching else 2)
    a.seconds = a.seconds or (60 if a.bench_batching else 20)
    if a.bench:
        return bench(a)
    if a.bench_batching:
        return bench_batching(a)
    with Stack(a.backend, a.model) as stack:
        r = run_locust(stack.url, a.users, a.seconds, a.policy, a.steps, Path(a.out))
    print(f"{r['streams']} rollouts ({r['rollouts_per_s']:.2f}/s), failures {r['failures']}, p50 {r['p50_s']:.2f} s, "
          f"p95 {r['p95_s']:.2f} s, first frame p95 {r['ttff_p95_s']:.2f} s; reports in {a.out}/")
    bad = []
    if r["failure_ratio"] > a.max_failure_ratio:
        bad.append(f"failure ratio {r['failure_ratio']:.3f} > {a.max_failure_ratio}")
    if r["p95_s"] > a.max_p95_s:
        bad.append(f"p95 {r['p95_s']:.2f} s > {a.max_p95_s} s")
    if r["streams"] == 0:
        bad.append("no rollout completed")
    if bad:
        print("FAIL: " + "; ".join(bad), file=sys.stderr)
        return 1
    print("PASS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
