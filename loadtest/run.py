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
import contextlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "server"), str(ROOT / "client")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """A gateway (embedded engine, or over a local Triton) on free loopback ports."""

    def __init__(self, backend: str, model: str, env: dict | None = None, log: Path | None = None):
        self.backend, self.model, self.extra_env = backend, model, dict(env or {})
        self.log = log  # the gateway's log lines (stderr) go here; None: discarded
        self.triton = None
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        env = dict(
            os.environ,
            DISK_MODEL=self.model,
            DISK_MAX_CONCURRENCY="64",
            PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}",
            **self.extra_env,
        )
        args = [sys.executable, "-m", "disk.cli", "serve", "--port", str(self.port), "--model", self.model]
        if self.backend == "triton":
            from disk.triton.launcher import TritonServer

            self.triton = TritonServer.on_free_ports(env={"DISK_MODEL": self.model}).start(timeout=180)
            args += ["--triton-url", self.triton.grpc_url]
        err = open(self.log, "w") if self.log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed in __exit__
        self.gateway = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=err)
        if self.log is not None:
            err.close()  # the gateway holds its own descriptor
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


# the scenarios: their locustfile, and the file of their records (one JSON line per stream or session)
SCENARIOS = {"rollouts": ("locustfile.py", "streams.jsonl"), "drive": ("drive_locustfile.py", "sessions.jsonl")}


def locust_records(
    url: str, users: int, seconds: int, policy: str, steps: int, out: Path, scenario: str = "rollouts"
) -> list[dict]:
    """locust headless on ``scenario`` for ``seconds``; its CSV and HTML reports in ``out``, and its
    records (one per stream or session, their exact durations: see the locustfiles)."""
    out.mkdir(parents=True, exist_ok=True)
    prefix = out / "stats"
    locustfile, records = SCENARIOS[scenario]
    record = out / records
    record.unlink(missing_ok=True)
    env = dict(os.environ, DISK_LT_POLICY=policy, DISK_LT_STEPS=str(steps), DISK_LT_RECORD=str(record))
    cmd = [
        sys.executable,
        "-m",
        "locust",
        "-f",
        str(ROOT / "loadtest" / locustfile),
        "--headless",
        "-u",
        str(users),
        "-r",
        str(users),
        "-t",
        f"{seconds}s",
        "--host",
        url,
        "--csv",
        str(prefix),
        "--html",
        str(out / "report.html"),
        "--only-summary",
        "--stop-timeout",
        "120",
    ]
    subprocess.run(
        cmd, env=env, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds + 300
    )
    return [json.loads(line) for line in record.read_text().splitlines()] if record.exists() else []


def run_locust(url: str, users: int, seconds: int, policy: str, steps: int, out: Path) -> dict:
    streams = locust_records(url, users, seconds, policy, steps, out)
    return {"users": users, "policy": policy, **stream_stats(streams, steps, seconds), "records": streams}


def session_stats(sessions: list[dict], seconds: float) -> dict:
    """The drive scenario's figures from its sessions' records: sessions, failed ones and their errors
    by status, completed steps per second over the run, percentiles of the step time (numpy's linear
    interpolation) and of the open (the handshake and the opened answer)."""
    steps = [t for s in sessions for t in s["steps_s"]]
    opens = [s["open_s"] for s in sessions if s["open_s"] is not None]
    failed = [s for s in sessions if s["error"]]
    by_status: dict[str, int] = {}
    for s in failed:
        by_status[str(s["status"])] = by_status.get(str(s["status"]), 0) + 1

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    n = len(sessions)
    return {
        "sessions": n,
        "failures": len(failed),
        "failure_ratio": len(failed) / n if n else 1.0,
        "errors": dict(sorted(by_status.items())),
        "steps": len(steps),
        "steps_per_s": len(steps) / seconds,
        "step_p50_s": pct(steps, 50),
        "step_p95_s": pct(steps, 95),
        "open_p50_s": pct(opens, 50),
    }


def stream_stats(streams: list[dict], steps: int, seconds: float) -> dict:
    """A cell's figures from its streams' exact durations (the locustfile's record): counts, completed
    rollout steps per second over the cell, and percentiles (numpy's linear interpolation; locust's
    CSV rounds a stream above 10 s to whole seconds). ``stream_s``: every successful stream's time,
    for intervals."""
    ok = [s for s in streams if not s["error"]]
    whole = [s["total_s"] for s in ok]
    first = [s["first_s"] for s in ok if s["first_s"] is not None]

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    n = len(streams)
    return {
        "streams": n,
        "failures": n - len(ok),
        "failure_ratio": (n - len(ok)) / n if n else 1.0,
        "rollouts_per_s": n / seconds,
        "steps_per_s": len(ok) * steps / seconds,
        "p50_s": pct(whole, 50),
        "p95_s": pct(whole, 95),
        "ttff_p50_s": pct(first, 50),
        "ttff_p95_s": pct(first, 95),
        "stream_s": whole,
    }


def brief(r: dict) -> dict:
    """A cell's result without its per-stream lists (for the console)."""
    return {k: v for k, v in r.items() if k not in ("stream_s", "records")}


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


def load() -> str:
    """The machine's load averages (1, 5, 15 min), for the record."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


BATCHING_TARGETS = {"throughput": 1.4, "p95": 0.6}  # issue 12: batched against serial, 4 users


def warm_up(url: str, policy: str, k: int, users: int = 1) -> None:
    """Unmeasured rollout steps, so that no cell pays for the gateway's first torch calls: one
    rollout step alone, then ``users`` at once (the merged calls of a batch of them take other
    kernels' first calls). Few diffusion steps: the first calls cost the same at any K, and the
    engine stats stay the cell's."""
    from concurrent.futures import ThreadPoolExecutor

    from disk_client.gateway import GatewayClient

    def one(seed: int) -> None:
        with GatewayClient(url, timeout=300) as client:
            client.rollout(steps=1, seed=seed, disk={"policy": policy, "diffusion_steps": min(k, 4)})

    one(0)
    with ThreadPoolExecutor(max_workers=users) as pool:
        list(pool.map(one, range(1, users + 1)))


def engine_stats(log: Path) -> dict | None:
    """The embedded engine's time accounting, as the gateway logged it when it stopped."""
    found = None
    for line in log.read_text(errors="replace").splitlines():
        if '"engine stats"' in line:
            with contextlib.suppress(ValueError):
                found = json.loads(line).get("engine")
    return found


def bench_batching(args) -> int:
    """The embedded engine serial (``DISK_BATCHING=off``, rollouts take turns step by step) against
    batched (``on``), each policy with ``--users`` concurrent users, in one run; the result goes to
    its own section of BENCHMARKS.md. The cells run ``--rounds`` times, interleaved, and each cell's
    figures pool its rounds' streams (the machine's speed drifts by a third within minutes: one cell
    each would compare a fast minute against a slow one). Each cell has a gateway of its own, warmed
    up by unmeasured rollout steps (:func:`warm_up`), whose engine reports where its time went
    (``engine`` of each round in batching.json: merged batch sizes per network, network, job and idle
    seconds)."""
    from disk.bench.report import cpu_counters, steal_share
    from disk.reporting import stamp

    taken = stamp()  # the machine, date and commit as the measurement starts
    args.niceness = os.nice(0)
    args.default_threads = torch_threads()
    os.environ["DISK_LT_K"] = str(args.k)  # the locust users' diffusion steps
    rounds: dict[tuple[str, int, str], list[dict]] = {}
    for i in range(args.rounds):
        for mode, threads in cells(args):
            env = {"DISK_BATCHING": mode, "DISK_THREADS": str(threads)}
            for policy in args.policies.split(","):
                out = Path(args.out) / f"batching-{mode}-{threads}t-{policy}" / f"round-{i + 1}"
                out.mkdir(parents=True, exist_ok=True)
                with Stack("embedded", args.model, env=env, log=out / "gateway.log") as stack:
                    warm_up(stack.url, policy, args.k, args.users)
                    before, counters = load(), cpu_counters()
                    r = run_locust(stack.url, args.users, args.seconds, policy, args.steps, out)
                    r["load"] = f"{before} before, {load()} after"
                    r["steal"] = steal_share(counters, cpu_counters())
                r["engine"] = engine_stats(out / "gateway.log")  # logged when the gateway stopped
                rounds.setdefault((mode, threads, policy), []).append(r)
                print(brief(r), flush=True)
    results = [pooled(rs, mode, threads, args) for (mode, threads, _), rs in rounds.items()]
    Path(args.out).mkdir(parents=True, exist_ok=True)
    saved = {"args": vars(args), "results": results, "provenance": taken}
    (Path(args.out) / "batching.json").write_text(json.dumps(saved, indent=1))
    return write_batching(results, args, taken)


def rounds_of(args) -> int:
    return int(args.__dict__.get("rounds", 1))  # results saved before rounds had one


def torch_threads() -> int:
    """torch's default intra-op thread count on this machine: the gateway's engine at its default settings."""
    import torch

    return torch.get_num_threads()


def pooled(rounds: list[dict], mode: str, threads: int, args) -> dict:
    """One cell's figures over all its rounds' streams, and each round's own (``rounds``)."""
    records = [rec for r in rounds for rec in r["records"]]
    r = {
        "users": args.users,
        "policy": rounds[0]["policy"],
        **stream_stats(records, args.steps, args.seconds * len(rounds)),
    }
    r.update(mode=mode, threads=threads, rounds=[{k: v for k, v in x.items() if k != "records"} for x in rounds])
    return r


def cells(args) -> list[tuple[str, int]]:
    """The (batching, engine threads) cells of ``--bench-batching``: serial at ``--engine-threads``
    (the single-thread engine), then batched at each of ``--batched-threads`` (default: torch's
    default count, the batched engine at its default settings, which the targets judge)."""
    batched = [int(t) for t in str(args.batched_threads or args.default_threads).split(",")]
    return [("off", args.engine_threads)] + [("on", t) for t in batched]


def _cell(r: dict) -> str:
    return f"{r['mode']}, {r.get('threads', 1)} thread(s)"


def _batching_intro(args) -> list[str]:
    """The section's heading, what was run, and the header of its table."""
    from disk.bench.report import STEAL_NOTE

    return [
        "<!-- bench:loadtest-batching:start -->",
        "## Continuous batching in the embedded engine (`make bench`: `python loadtest/run.py --bench-batching`)",
        "",
        f"The gateway's embedded backend with `DISK_BATCHING=off` (the serial engine: concurrent rollouts take "
        f"turns on the engine thread step by step) and `on` (they advance together, one network call per "
        f"diffusion step for all of them), side by side in one run: locust, headless, {args.users} concurrent "
        f"users, {args.seconds} s per cell and round, {rounds_of(args)} round(s) with the cells interleaved "
        f"(each cell's figures pool its rounds' streams), rollouts of {args.steps} steps, model {args.model}, "
        f"K = {args.k}, torch threads on the engine thread as in the table (the serial engine at "
        f"{args.engine_threads}: today's single-thread engine; torch's default here: "
        f"{args.__dict__.get('default_threads', '?')}), on the project's 2-core CPU machine shared with other "
        "work (load averages 1 / 5 / 15 min before the first round and after the last; locust runs on the same "
        f"machine; niceness {args.niceness}); {STEAL_NOTE}.",
        "",
        "| batching, engine threads | policy | users | rollouts | rollout steps / s (each round) | p50 stream [s] | p95 stream [s] | p95 first frame [s] | failures | load | steal (each round) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]


def _batching_rows(results: list[dict]) -> list[str]:
    """A row of the table per cell (its rounds' throughputs, loads and steal shares in it)."""
    from disk.bench.report import fmt_steal

    lines = []
    for r in results:
        each = ", ".join(f"{x['steps_per_s']:.2f}" for x in r.get("rounds", [r]))
        loads = [x["load"] for x in r.get("rounds", [r])]
        load_text = f"{loads[0].split(' before')[0]} before, {loads[-1].split('before, ')[-1]}"
        lines.append(
            f"| {_cell(r)} | {r['policy']} | {r['users']} | {r['streams']} | {r['steps_per_s']:.2f} ({each}) | "
            f"{r['p50_s']:.2f} | {r['p95_s']:.2f} | {r['ttff_p95_s']:.2f} | {r['failures']}/{r['streams']} | "
            f"{load_text} | {', '.join(fmt_steal(x.get('steal')) for x in r.get('rounds', [r]))} |"
        )
    return lines


def _engine_time(results: list[dict]) -> list[str]:
    """Where the engine thread's time went in each cell and round (none without the engine's stats)."""
    engine = [(r, i, x["engine"]) for r in results for i, x in enumerate(r.get("rounds", [r])) if x.get("engine")]
    if not engine:
        return []
    lines = [
        "",
        "Where the engine thread's time went in each cell and round (from the gateway's engine stats; the "
        "warm-up steps of K <= 4 included): seconds in network calls, in other engine work (preparing requests, "
        "and with batching off the serial engine's steps), idle; mean samples per VisDiT / TrajDiT call.",
        "",
    ]
    for r, i, e in engine:
        mean = {k: e["samples"][k] / e["calls"][k] if e["calls"][k] else 0.0 for k in ("vision", "trajectory")}
        lines.append(
            f"- {_cell(r)} / {r['policy']}, round {i + 1}: network {e['network_s']:.1f} s, jobs "
            f"{e['jobs_s']:.1f} s ({e['jobs']}), idle {e['idle_s']:.1f} s; samples per call: VisDiT "
            f"{mean['vision']:.2f}, TrajDiT {mean['trajectory']:.2f}"
        )
    return lines


def _batching_targets(results: list[dict], args) -> list[str]:
    """Each batched cell against the serial one of its policy, and the verdict on the targets."""
    serial = {r["policy"]: r for r in results if r["mode"] == "off"}
    lines = [
        "",
        "Batched against serial (targets of issue 12: throughput >= "
        f"{BATCHING_TARGETS['throughput']}x, p95 stream time <= {BATCHING_TARGETS['p95']}x):",
        "",
    ]
    ok = True
    for on in (r for r in results if r["mode"] == "on"):
        policy = on["policy"]
        off = serial[policy]
        tput = on["steps_per_s"] / off["steps_per_s"] if off["steps_per_s"] else float("nan")
        p95 = on["p95_s"] / off["p95_s"] if off["p95_s"] else float("nan")
        met_t, met_p = tput >= BATCHING_TARGETS["throughput"], p95 <= BATCHING_TARGETS["p95"]
        judged = on.get("threads") == args.__dict__.get("default_threads", on.get("threads"))
        if judged:  # the targets are of the batched engine at its default settings
            ok &= met_t and met_p
        interval, spans = "", ""
        if on.get("stream_s") and off.get("stream_s"):  # results saved before the exact record have none
            ci = p95_ratio_ci(on["stream_s"], off["stream_s"])
            interval = f" [{ci.lo:.2f}, {ci.hi:.2f}]"
            spans = ", the interval spans the goal" if not ci.excludes(BATCHING_TARGETS["p95"]) else ""
        lines.append(
            f"- policy `{policy}`, batched at {on.get('threads', 1)} thread(s) against serial at "
            f"{off.get('threads', 1)}: throughput {tput:.2f}x ({'met' if met_t else 'NOT met'}), "
            f"p95 stream time {p95:.2f}x{interval} ({'met' if met_p else 'NOT met'}{spans})"
            + ("" if judged else " (for the record: not the engine's default thread count, which the targets judge)")
        )
    return lines + ["", f"Targets at the batched engine's default settings: {'met' if ok else 'NOT met'}."]


def _batching_notes(args) -> list[str]:
    """How to read the figures (what batching saves and what it does not), and the section's end."""
    return [
        "",
        "Throughput is completed rollout steps per second over the cell's time (it moves in steps of one stream: "
        f"{args.steps} rollout steps over the cell's {args.seconds * rounds_of(args)} s in all); p95 is of whole streams, from their exact "
        "durations (with a few dozen streams per cell it is close to their maximum). In brackets, the p95 ratio's "
        "95% bootstrap interval, the two cells' streams resampled each on its own; the streams of a cell are not "
        "independent (a batched generation's streams end together), so the interval is, if anything, too narrow. "
        "What batching saves: per diffusion step the "
        "serial engine makes one network call per rollout, the batched one a single call for all rollouts that "
        "compute at that step (the MST and the decoder likewise once per rollout step), which pays where a call's "
        "cost grows less than linearly with its samples. What it does not save: preparing a request (the context "
        "encode), the gateway's PNG and JSON work and locust's own, all on the same 2 cores; and with DISK the "
        "rollouts' per-sample decisions differ, so fewer samples share each call, and a newcomer's MST and "
        "TrajDiT calls run alone while the others' VisDiT calls wait for it (short streams make newcomers "
        "frequent). The load columns say how far each cell's conditions were from an idle machine (2 cores: a "
        "load well above 2 leaves the engine thread a small and varying share of a core, and cells then differ by "
        "noise of the order of the effect).",
        "",
        "<!-- bench:loadtest-batching:end -->",
        "",
    ]


def write_batching(results: list[dict], args, taken: dict[str, str], rendered: bool = False) -> int:
    """The section of BENCHMARKS.md from measured results (``--render-batching`` re-renders saved ones,
    ``rendered``); ``taken``: the machine, date and commit of the measurement (:func:`disk.reporting.stamp`)."""
    from disk.reporting import write_section

    lines = _batching_intro(args) + _batching_rows(results) + _engine_time(results)
    lines += _batching_targets(results, args) + _batching_notes(args)
    command = (
        f"python loadtest/run.py --bench-batching --users {args.users} --seconds {args.seconds} "
        f"--rounds {rounds_of(args)} --steps {args.steps} --k {args.k}"
        + (" (re-rendered by --render-batching)" if rendered else "")
    )
    write_section(ROOT / "BENCHMARKS.md", "\n".join(lines), "loadtest-batching", command=command, taken=taken)
    print("\n".join(lines))
    return 0  # a bench: it reports the targets (above), a miss is a result, not a failure


def p95_ratio_ci(batched: list[float], serial: list[float]):
    """The batched cell's p95 stream time over the serial cell's, with its bootstrap interval."""
    from disk.evaluation.stats import unpaired_bootstrap

    return unpaired_bootstrap(lambda x, y: float(np.percentile(x, 95) / np.percentile(y, 95)), batched, serial)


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
