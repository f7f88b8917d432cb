"""The batching benchmark of the load test (``python loadtest/run.py --bench-batching``): the embedded
engine serial (``DISK_BATCHING=off``) against batched (``on``) through the gateway, its rounds and
cells, and its section of BENCHMARKS.md (also re-rendered from a saved batching.json by
``--render-batching``)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np
from stack import ROOT, Stack, brief, run_locust, stream_stats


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
