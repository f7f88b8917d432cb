"""``make loadtest``: start a local stack, run locust headless for a bounded time, write CSV and HTML
reports, and fail when the failure ratio or the p95 of a stream exceeds its bound.

    python loadtest/run.py [--backend embedded|triton] [--users 4] [--seconds 30] [--policy disk]
                           [--max-failure-ratio 0.01] [--max-p95-s 60] [--out out/loadtest]
    python loadtest/run.py --scenario drive [--users 4] [--seconds 30] [--steps 3]
        # interactive sessions over WebSocket /v1/drive (embedded backend): bounds on failed sessions, p95 step
    python loadtest/run.py --bench   # the table of BENCHMARKS.md: concurrencies x policies x backends
    python loadtest/run.py --bench-batching [--users 4] [--seconds 120] [--batched-threads 1,2]
        # the embedded engine serial (DISK_BATCHING=off) against batched (on), side by side in one run
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from batching import bench_batching, write_batching
from stack import ROOT, SCENARIOS, Stack, brief, locust_records, run_locust, session_stats


def bench(args) -> int:
    from disk.reporting import stamp, write_section

    taken = stamp()  # the machine, date and commit as the measurement starts
    results = []
    for backend in ("embedded", "triton"):
        with Stack(backend, args.model) as stack:
            for policy in ("none", "disk"):
                for users in (1, 4):
                    r = run_locust(
                        stack.url,
                        users,
                        args.seconds,
                        policy,
                        args.steps,
                        Path(args.out) / f"{backend}-{policy}-{users}",
                    )
                    r["backend"] = backend
                    results.append(r)
                    print(brief(r), flush=True)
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
        lines.append(
            f"| {r['backend']} | {r['policy']} | {r['users']} | {r['rollouts_per_s']:.2f} | {r['steps_per_s']:.2f} | "
            f"{r['p50_s']:.2f} | {r['p95_s']:.2f} | {r['ttff_p50_s']:.2f} | {r['ttff_p95_s']:.2f} | {r['failures']}/{r['streams']} |"
        )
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
    command = f"python loadtest/run.py --bench --model {args.model} --seconds {args.seconds} --steps {args.steps}"
    write_section(ROOT / "BENCHMARKS.md", "\n".join(lines), "loadtest", command=command, taken=taken)
    return 0


def drive(a) -> int:
    """The drive scenario (interactive sessions over WebSocket ``/v1/drive``), pass/fail on the share of
    failed sessions and the p95 step time."""
    if a.backend != "embedded":
        print(
            "FAIL: --scenario drive: the embedded backend drives sessions (the Triton backend does not)",
            file=sys.stderr,
        )
        return 2
    with Stack(a.backend, a.model) as stack:
        sessions = locust_records(stack.url, a.users, a.seconds, a.policy, a.steps, Path(a.out), "drive")
    r = session_stats(sessions, a.seconds)
    errors = ", ".join(f"{status}: {n}" for status, n in r["errors"].items()) or "none"
    print(
        f"{r['sessions']} sessions, {r['steps']} steps ({r['steps_per_s']:.2f}/s), failed sessions {r['failures']} "
        f"(by status: {errors}), step p50 {r['step_p50_s']:.2f} s, p95 {r['step_p95_s']:.2f} s, open p50 "
        f"{r['open_p50_s']:.2f} s; reports in {a.out}/"
    )
    bad = []
    if r["failure_ratio"] > a.max_failure_ratio:
        bad.append(f"failure ratio {r['failure_ratio']:.3f} > {a.max_failure_ratio} (by status: {errors})")
    if r["step_p95_s"] > a.max_p95_s:
        bad.append(f"step p95 {r['step_p95_s']:.2f} s > {a.max_p95_s} s")
    if r["steps"] == 0:
        bad.append("no step completed")
    if bad:
        print("FAIL: " + "; ".join(bad), file=sys.stderr)
        return 1
    print("PASS")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", choices=["embedded", "triton"], default="embedded")
    p.add_argument(
        "--scenario",
        choices=list(SCENARIOS),
        default="rollouts",
        help="rollouts: users stream rollouts (POST /v1/rollouts); drive: users drive interactive sessions "
        "over WebSocket /v1/drive, --steps steps each (loadtest/drive_locustfile.py)",
    )
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--users", type=int, default=None, help="concurrent users (2; --bench-batching: 4)")
    p.add_argument(
        "--seconds",
        type=int,
        default=None,
        help="seconds per cell (20; --bench-batching: 90 per round: a 60 s cell holds too few streams of `none`)",
    )
    p.add_argument("--steps", type=int, default=3, help="rollout steps per stream (drive: steps per session)")
    p.add_argument("--policy", default="disk")
    p.add_argument("--max-failure-ratio", type=float, default=0.01)
    p.add_argument("--max-p95-s", type=float, default=60.0, help="bound on the p95 stream time (drive: step time)")
    p.add_argument("--out", default=str(ROOT / "out" / "loadtest"))
    p.add_argument("--bench", action="store_true")
    p.add_argument("--render-batching", metavar="JSON", help="rewrite the batching section from a saved batching.json")
    p.add_argument("--k", type=int, default=100, help="--bench-batching: diffusion steps K of the rollouts")
    p.add_argument(
        "--engine-threads",
        type=int,
        default=1,
        help="--bench-batching: torch threads of the gateway's engine (DISK_THREADS; 1: the single-thread engine)",
    )
    p.add_argument(
        "--batched-threads",
        default=None,
        help="--bench-batching: the batched cells' engine threads, comma-separated (default: torch's default "
        "count, the engine's default settings: the cells the targets judge)",
    )
    p.add_argument(
        "--rounds", type=int, default=2, help="--bench-batching: rounds of the cells, interleaved (pooled per cell)"
    )
    p.add_argument("--policies", default="disk,none", help="--bench-batching: the policies measured")
    p.add_argument(
        "--bench-batching",
        action="store_true",
        help="embedded engine, DISK_BATCHING off against on, side by side (its BENCHMARKS.md section)",
    )
    a = p.parse_args(argv)
    a.users = a.users or (4 if a.bench_batching else 2)
    a.seconds = a.seconds or (90 if a.bench_batching else 20)
    if a.bench:
        return bench(a)
    if a.bench_batching:
        return bench_batching(a)
    if a.render_batching:
        saved = json.loads(Path(a.render_batching).read_text())
        # results saved before they carried their provenance: its machine, date and commit are unknown
        taken = saved.get("provenance", {})
        return write_batching(saved["results"], argparse.Namespace(**saved["args"]), taken, rendered=True)
    if a.scenario == "drive":
        return drive(a)
    with Stack(a.backend, a.model) as stack:
        r = run_locust(stack.url, a.users, a.seconds, a.policy, a.steps, Path(a.out))
    print(
        f"{r['streams']} rollouts ({r['rollouts_per_s']:.2f}/s), failures {r['failures']}, p50 {r['p50_s']:.2f} s, "
        f"p95 {r['p95_s']:.2f} s, first frame p95 {r['ttff_p95_s']:.2f} s; reports in {a.out}/"
    )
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
