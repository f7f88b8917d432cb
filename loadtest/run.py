"""``make loadtest``: start a local stack, run locust headless for a bounded time, write CSV and HTML
reports, and fail when the failure ratio or the p95 of a stream exceeds its bound.

    python loadtest/run.py [--backend embedded|triton] [--users 4] [--seconds 30] [--policy disk]
                           [--max-failure-ratio 0.01] [--max-p95-s 60] [--out out/loadtest]
    python loadtest/run.py --bench   # the table of BENCHMARKS.md: concurrencies x policies x backends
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

    def __init__(self, backend: str, model: str):
        self.backend, self.model = backend, model
        self.triton = None
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        env = dict(os.environ, DISK_MODEL=self.model, DISK_MAX_CONCURRENCY="64", PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}")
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", choices=["embedded", "triton"], default="embedded")
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--users", type=int, default=2)
    p.add_argument("--seconds", type=int, default=20)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--policy", default="disk")
    p.add_argument("--max-failure-ratio", type=float, default=0.01)
    p.add_argument("--max-p95-s", type=float, default=60.0)
    p.add_argument("--out", default=str(ROOT / "out" / "loadtest"))
    p.add_argument("--bench", action="store_true")
    a = p.parse_args(argv)
    if a.bench:
        return bench(a)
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
