"""The markdown of the Triton section of ``make bench`` (:mod:`disk.bench.triton`) from a measurement:
the latency table, the serving overheads, Triton's floor and the projection at Epona's size, the
throughputs, the sizing sweep and the targets of issue 12 against their goals."""

from __future__ import annotations

import os
import statistics

import numpy as np

from ..evaluation.stats import Estimate, bootstrap
from .report import STEAL_NOTE, fmt_steal
from .triton import PER_EVALUATION, POLICIES, SECTION
from .triton_sizing import BIG_CASE, BIG_COND_BYTES, SHIPPED_VARIANT, choose

TARGET_RATIO = 1.2  # issue 12: Triton within 1.2x of the embedded path per rollout step


def median_ratio_ci(a: list, b: list) -> Estimate:
    """The median step time of path ``a`` over path ``b``'s, with a paired bootstrap interval: the
    paths' steps are paired by position (the same seed and step, run in the same interleaved round;
    a path cut short by its time budget pairs its first steps only)."""
    n = min(len(a), len(b))
    ta, tb = [t for t, _ in a[:n]], [t for t, _ in b[:n]]
    ratio = bootstrap(lambda x, y: float(np.median(x) / np.median(y)), ta, tb)
    # the point value is of every step measured (the table's medians), the interval of the pairs
    value = statistics.median(t for t, _ in a) / statistics.median(t for t, _ in b)
    return Estimate(value, ratio.lo, ratio.hi, ratio.level, n)


def _evals(item) -> float:
    r = item[1]
    if hasattr(r, "records"):
        return float(r.evaluations("trajectory")[0] + r.evaluations("vision")[0])
    ev = r.event.evaluations  # a client Step: the step event's counts per sample
    return float(ev.trajectory[0] + ev.vision[0])


def _render_intro(res: dict) -> list[str]:
    """The section's heading, what was measured, under which load, and the latency table's header."""
    alone = int(res.get("threads_alone") or 0)
    load = res.get("load", {})
    return [
        f"<!-- bench:{SECTION}:start -->",
        "## Triton path against the embedded path (`make bench`)",
        "",
        f"Tiny model ({res.get('weights', 'random weights')}, the same in every path), batch 1, K = 100, CPU, same seeds and settings; Triton 2.51 from the "
        "nvidia-pytriton wheel, gRPC streaming to `disk_rollout`, networks reached by BLS `async_exec`, one "
        f"torch thread per model process (the CPU configuration){_alone_text(alone)}. Two Triton servers, both up: `triton` is the "
        "default (`triton_sampling` `per_branch`: each branch's whole sampling, its K diffusion steps and "
        "the controller with them, is one request to the branch model, so a rollout step makes three BLS "
        "requests: MST, TrajDiT, VisDiT); `triton (per evaluation)` sends one request per computed diffusion "
        "step, the packed MST conditioning to each branch model once per rollout step (COND cache). "
        "Median seconds per rollout step. "
        f"Load averages (1/5/15 min) at the start: {load.get('start', '?')}, after the rollouts: "
        f"{load.get('rollouts', '?')}"
        + (f", after the sizing sweep: {load['sizing']}" if "sizing" in load else "")
        + " (2 cores shared with other work: read every figure with that load in mind); "
        + f"{STEAL_NOTE}, over the rollouts: {fmt_steal(res.get('steal'))}.",
        "",
        "| policy | path | rollout steps measured | median s / rollout step | evaluations / step | server-side components (MST / TrajDiT / VisDiT / controller, ms) |",
        "|---|---|---|---|---|---|",
    ]


def _latency_table(lat: dict) -> tuple[list[str], dict]:
    """The latency table's rows, and the median step time and evaluations per step by (policy, path)."""
    lines, med = [], {}
    for policy, rows in lat.items():
        for path, items in rows.items():
            m = statistics.median(t for t, _ in items)
            ev = statistics.fmean(_evals(x) for x in items)
            med[(policy, path)] = (m, ev)
            tim = [x[1].event.timings if path.startswith("triton") else x[1].timings for x in items]
            comp = " / ".join(
                f"{1000 * statistics.median(t[c] for t in tim):.0f}"
                for c in ("mst_s", "trajectory_s", "vision_s", "controller_s")
            )
            lines.append(f"| {policy} | {path} | {len(items)} | {m:.3f} | {ev:.1f} | {comp} |")
    return lines, med


def _overheads(med: dict, alone: int, k: int) -> tuple[list[str], float, str]:
    """The serving overheads (per rollout step, per evaluation, per skipped step) and DISK's speedups;
    returns their lines, the overhead per evaluation and the per-evaluation path measured."""
    pe = PER_EVALUATION if ("none", PER_EVALUATION) in med else "triton"
    like, n_like = _embedded_like_triton(alone, med)
    en, ed = med[("none", like)][0], med[("disk", like)][0]
    tn, td = med[("none", pe)][0], med[("disk", pe)][0]
    per_eval = (tn - en) / (2 * k)
    ev_d = med[("disk", pe)][1]
    skipped = 2 * k - ev_d
    per_skip = ((td - ed) - per_eval * ev_d) / skipped if skipped else float("nan")
    bn, bd = med[("none", "triton")][0], med[("disk", "triton")][0]
    lines = [
        "",
        f"- `triton` (the default, a branch per request): Triton minus embedded at {_threads_text(n_like)}, per rollout step: "
        f"**{1000 * (bn - en):+.0f} ms** (`none`), **{1000 * (bd - ed):+.0f} ms** (`disk`); three BLS requests a step",
        f"- `{pe}`: serving overhead per network evaluation (policy `none`, Triton minus embedded at {_threads_text(n_like)}, "
        f"over {2 * k} evaluations): **{1000 * per_eval:.2f} ms**",
        f"- `{pe}`: serving overhead per skipped step (policy `disk`: Triton minus embedded, less {ev_d:.0f} "
        f"evaluations at the per-evaluation overhead, over {skipped:.0f} skipped steps): **{1000 * per_skip:.3f} ms** "
        "(a skipped step issues no request, which the tests check on Triton's own request counters; what "
        "remains is the orchestrator's per-step work and the noise of a difference of medians)",
        f"- DISK speedup per rollout step: `triton` {bn / bd:.2f}x, `{pe}` {tn / td:.2f}x, {like} {en / ed:.2f}x",
    ]
    return lines, per_eval, pe


def _render_targets(res: dict, med: dict, pe: str) -> list[str]:
    """The targets of issue 12 this section measures, each against its goal."""
    lat, dt = res["latency"], res["threads"]
    alone = int(res.get("threads_alone") or 0)
    load = res.get("load", {})
    lines = [
        "",
        "### Targets (issue 12) against their goals",
        "",
        # the targets' rollouts ran between these two readings (the sizing sweep's own load comes after)
        *(caveat := _load_caveat({k: v for k, v in load.items() if k in ("start", "rollouts")})),
        "The ratios are of medians; in brackets their 95% bootstrap interval, resampling the rollout "
        "steps as pairs (the same seed and step of both paths, run in one interleaved round).",
        "",
        "| target | goal | measured [95% CI] | met |",
        "|---|---|---|---|",
    ]
    for policy in POLICIES:
        for path in (f"embedded ({dt} threads)", "embedded (1 thread)"):
            ratio = median_ratio_ci(lat[policy]["triton"], lat[policy][path])
            what = "at default settings" if path != "embedded (1 thread)" else _one_thread_text(alone)
            met = "yes" if ratio.value <= TARGET_RATIO else "no"
            if ratio.lo <= TARGET_RATIO < ratio.hi:
                met += " (the interval spans the goal)"
            lines.append(
                f"| Triton / embedded per rollout step, policy `{policy}` (embedded {what}) | <= {TARGET_RATIO:.1f}x "
                f"| {ratio.value:.2f}x [{ratio.lo:.2f}, {ratio.hi:.2f}] | {met}{' (under load: not evidence)' if caveat else ''} |"
            )
    if pe != "triton":
        for policy in POLICIES:
            r = med[(policy, pe)][0] / med[(policy, f"embedded ({dt} threads)")][0]
            lines.append(
                f"| the same with `triton_sampling` `per_evaluation` (not the default), policy `{policy}` "
                f"(embedded at default settings) | <= {TARGET_RATIO:.1f}x | {r:.2f}x | "
                f"{'yes' if r <= TARGET_RATIO else 'no'} (for the record: not the target's path) |"
            )
    if res.get("floor"):
        f = res["floor"]
        for branch, ours in (("trajectory", "ours (trajdit), COND by key"), ("vision", "ours (visdit), COND by key")):
            # the orchestrator's way, async_exec (the floor's exec cases are shown beside, not used here)
            added = f["calls"][(branch, ours)] - f["eval_ms"][branch] - f["calls"][(branch, "floor, COND by key")]
            lines.append(
                f"| our cost per {branch} call beyond Triton's floor and the network itself | as near 0 as measurable "
                f"| {added:+.2f} ms | (no fixed goal) |"
            )
    return lines


def render(res: dict, k: int = 100) -> str:
    """The section of BENCHMARKS.md of a measurement ``res`` (:func:`disk.bench.triton.run`) with ``k``
    diffusion steps."""
    alone = int(res.get("threads_alone") or 0)  # 0: not recorded (results of before), or not set
    rows, med = _latency_table(res["latency"])
    overheads, per_eval, pe = _overheads(med, alone, k)
    lines = _render_intro(res) + rows + overheads
    lines += _render_floor(res, per_eval, k)
    lines += ["", "| path | policy | concurrent rollouts | rollout steps / s |", "|---|---|---|---|"]
    for (path, policy, n), v in res["throughput"].items():
        lines.append(f"| {path} | {policy} | {n} | {v:.2f} |")
    lines += _render_where(res, per_eval)
    if res.get("sizing"):
        lines += _render_sizing(res["sizing"], res.get("sizing_rollouts"))
    lines += _render_targets(res, med, pe)
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def _embedded_like_triton(alone: int, med: dict) -> tuple[str, int]:
    """The embedded row that computes with the torch threads Triton's networks used here: each
    rollout of the latency rows is the orchestrator's only one, so they computed with its
    ``threads_alone`` (0: each model's own count, 1 in the CPU configuration)."""
    n = max(alone, 1)
    path = "embedded (1 thread)" if n == 1 else f"embedded ({n} threads)"
    return (path, n) if ("none", path) in med else ("embedded (1 thread)", 1)


def _threads_text(n: int) -> str:
    return "1 thread" if n == 1 else f"{n} threads (as Triton's networks computed: `threads_alone`)"


def _alone_text(n: int) -> str:
    if n <= 1:
        return ""
    return (
        f", and {n} (`threads_alone`) for the networks and the decoder of a rollout that is the "
        "orchestrator's only one, as every rollout of the latency rows is"
    )


def _one_thread_text(n: int) -> str:
    if n <= 1:
        return "held to 1 thread, the stricter comparison"
    return f"held to 1 thread, where Triton's networks computed these lone rollouts at {n} (`threads_alone`)"


def _load_caveat(load: dict) -> list[str]:
    """A verdict measured on an overloaded machine says so: Triton's several processes then get a
    larger share of the cores than the one embedded process, and OpenMP's spinning threads can make
    a 2-thread process 40x slower."""
    try:
        worst = max(float(v.split()[0]) for v in load.values())
    except (ValueError, IndexError):
        return []
    cores = os.cpu_count() or 1
    if worst <= cores:
        return []
    return [
        f"**Measured under a 1-minute load average of up to {worst:.1f} on {cores} cores**: the verdicts below "
        "are not evidence either way. Triton's four model processes compete for the cores as four, the "
        "embedded engine as one process, and the embedded engine at 2 threads meets the OpenMP spinning "
        "described above; rerun `make bench` on an idle machine to judge the targets.",
        "",
    ]


def _render_where(res: dict, per_eval: float) -> list[str]:
    f = res.get("floor")
    floor = (
        f" Triton's floor, a round trip to a model that evaluates nothing, is "
        f"{statistics.fmean(f['calls'][(b, 'floor, COND by key')] for b in ('trajectory', 'vision')):.2f} ms of it;"
        if f
        else ""
    )
    return [
        "",
        "Where the time goes. Per evaluation: every computed diffusion step is one BLS request, "
        f"{1000 * per_eval:.2f} ms per evaluation over whole rollout steps.{floor} the rest is our per-request "
        "work in two python stubs (the orchestrator builds the request and reads the answer by DLPack; the "
        "branch model validates each input, looks its COND rows up and answers by DLPack), waiting to be "
        "scheduled (a round trip wakes the server, the orchestrator's stub and the branch model's stub in "
        "turn), and a forward that costs more CPU time in a stub that sleeps between requests than in a "
        "process that never sleeps (measured: see the hand-written section below). Per branch (the default): "
        "a branch's K evaluations run back to back in its model's process, so what Triton adds is three round "
        "trips a rollout step and the sampling request's bytes (the noise, COND once, the grid; the record "
        "back). With 4 concurrent rollouts, per evaluation, the dynamic batcher merges their requests at each "
        "diffusion step; per branch, a branch model runs one rollout's sampling after another while the other "
        "branch model serves another rollout. (With torch's default 2 threads per process, OpenMP threads "
        "spinning on the oversubscribed cores made 4 concurrent rollouts about 10x slower than 1; hence one "
        "thread per model process. The embedded path at its default thread count suffers the same on a loaded "
        "machine, which the table above shows when it happens.)",
    ]


EPONA_COND_BYTES = 515 * 2048 * 4  # Epona (nuPlan): 515 MST tokens x 2048 per sample, fp32 on the wire
EPONA_X_BYTES = {"trajectory": 15 * 3 * 4, "vision": 512 * 32 * 4}


def _render_floor(res: dict, per_eval: float, k: int) -> list[str]:
    f = res.get("floor")
    if not f:
        return []
    c, e, cb = f["calls"], f["eval_ms"], f["cond_bytes"]
    lines = [
        "",
        "### Triton's floor beside our models (BLS round trips from inside a stub, batch 1, medians)",
        "",
        f"`floor_bls` (generated into a temp repository by the bench) times BLS `async_exec` (and, marked *sync exec*, `exec`) round trips to a trivial "
        f"python model that answers a copy of X (`floor_echo_*`, our tensor shapes and names), and the same requests to "
        f"our `trajdit` / `visdit`; a request either names its COND rows by key (what the orchestrator sends after the "
        f"first request of a rollout step) or carries COND ({cb / 1000:.0f} KB a sample on tiny). The network itself, "
        "evaluated in the bench process at 1 thread on the same tensors: "
        + ", ".join(f"{b} {v:.2f} ms" for b, v in e.items())
        + ".",
        "",
        "| branch | request | ms per round trip | less the network itself (ms) |",
        "|---|---|---|---|",
    ]
    for (branch, what), ms in c.items():
        net = ms - e[branch] if what.startswith("ours") else ms
        lines.append(f"| {branch} | {what} | {ms:.2f} | {net:.2f} |")
    call = statistics.fmean(c[(b, "floor, COND by key")] for b in ("trajectory", "vision"))
    # the per-byte cost from the 4 MB COND (a 75 KB one adds about as much as the medians' noise)
    per_byte = (
        statistics.fmean(c[(b, BIG_CASE)] - c[(b, "floor, COND by key")] for b in ("trajectory", "vision"))
        / BIG_COND_BYTES
    )
    per_mb = per_byte * 2**20
    # Epona at batch 1, policy none: 2K evaluations a rollout step
    before = sum(k * (call + (EPONA_COND_BYTES + x) * per_byte) for x in EPONA_X_BYTES.values())
    after = sum(k * (call + x * per_byte) + EPONA_COND_BYTES * per_byte for x in EPONA_X_BYTES.values())
    per_branch = 3 * call + sum(EPONA_COND_BYTES + 2 * x for x in EPONA_X_BYTES.values()) * per_byte
    lines += [
        "",
        f"From the floor: a BLS round trip costs **{call:.2f} ms** per call on this machine, and each further byte "
        f"**{per_mb:.2f} ms per MB** ({BIG_CASE} minus COND by key, over its size, the mean of both echo models). "
        "Our requests cost what the floor costs plus the "
        f"network plus our own validation, cache lookup and DLPack hand-over (the last column); measured over whole "
        f"rollout steps the overhead per evaluation is {1000 * per_eval:.2f} ms (above).",
        "",
        f"Projection at Epona's size (COND {EPONA_COND_BYTES / 2**20:.1f} MB a sample, X {EPONA_X_BYTES['trajectory']} B / {EPONA_X_BYTES['vision'] // 1024} KB, K = {k} per branch, "
        f"batch 1, policy `none`, from these CPU per-call and per-byte costs): sending COND with every request would "
        f"add about **{before / 1000:.2f} s** per rollout step; sending it once per branch model and rollout step, "
        f"about **{after / 1000:.2f} s**, of which {2 * k * call / 1000:.2f} s is the per-call floor "
        f"({2 * k} calls) and the rest bytes. On a GPU the evaluations cost a few ms each, so the per-call floor "
        "(BLS round trips skipped steps do not make) then sets what Triton adds; GPU tensors cross between the "
        "stubs as CUDA IPC handles rather than copies (not measured here: no GPU figures exist). Per branch "
        f"(the default): three calls a rollout step and COND once to each branch model, about "
        f"**{per_branch / 1000:.2f} s** a rollout step, whatever K and the policy.",
    ]
    return lines


def _render_sizing(sizing: dict, rollouts: dict | None = None) -> list[str]:
    lines = [
        "",
        "### Sizing: throughput and latency against concurrency (each network model, batch-1 requests)",
        "",
        "perf_analyzer is not to be had here (the PyPI `perf-analyzer` name holds a 2 KB placeholder; the "
        "nvidia-pytriton and tritonclient wheels do not ship it), so our own client uses its concurrency "
        "method: N gRPC clients each keep one synchronous request outstanding for a 1.5 s window after "
        "3 warm-up requests; the network models only (no orchestrator), branch requests carrying COND.",
        "",
        "| configuration | model | concurrency | requests / s | p50 ms | p95 ms |",
        "|---|---|---|---|---|---|",
    ]
    for (v, m, c), r in sizing.items():
        lines.append(f"| {v} | {m} | {c} | {r['throughput']:.1f} | {r['p50_ms']:.2f} | {r['p95_ms']:.2f} |")
    conc = sorted({c for _, _, c in sizing})
    picks = choose(sizing)
    lines += [
        "",
        "Chosen per model (best throughput at the highest concurrency among the configurations whose "
        "p50 at concurrency 1 is within 10% of the best):",
        "",
    ]
    for m, pick in picks.items():
        lines.append(
            f"- `{m}`: {pick} ({sizing[(pick, m, conc[-1])]['throughput']:.1f} requests/s at concurrency {conc[-1]}, "
            f"p50 {sizing[(pick, m, conc[0])]['p50_ms']:.2f} ms at 1)"
        )
    if not rollouts:
        lines += ["", f"Every model's choice is the shipped configuration ({SHIPPED_VARIANT}): nothing to change."]
        return lines
    lines += [
        "",
        "Whole rollouts through `disk_rollout` (the sizing's choice per model against the shipped "
        f"configuration: {SHIPPED_VARIANT}, for every model; both servers up at once, their cells "
        f"interleaved; each cell a set of concurrent rollouts, {len(next(iter(rollouts.values())))} cells "
        "each), the orchestrator at its default `triton_sampling` (`per_branch`: a branch's sampling per "
        "request, so a second instance of a branch model lets two rollouts sample that branch at once): "
        "rollout steps / s.",
        "",
        "| configuration | policy | concurrent rollouts | rollout steps / s (each cell) | median |",
        "|---|---|---|---|---|",
    ]
    for (cname, policy, n), vals in rollouts.items():
        cells = ", ".join(f"{v:.2f}" for v in vals)
        lines.append(f"| {cname} | {policy} | {n} | {cells} | {statistics.median(vals):.2f} |")
    lines.append("")
    ratio = {}
    for policy in POLICIES:
        for n in sorted({n for _, _, n in rollouts}):
            r = statistics.median(rollouts[("chosen", policy, n)]) / statistics.median(rollouts[("shipped", policy, n)])
            ratio[(policy, n)] = r
            lines.append(f"- policy `{policy}`, {n} concurrent: the choice over the shipped configuration {r:.2f}x")
    gains = all(r >= 1.05 for (_, n), r in ratio.items() if n > 1)
    alone = all(r >= 0.95 for (_, n), r in ratio.items() if n == 1)
    worst_alone = min((r for (_, n), r in ratio.items() if n == 1), default=float("nan"))
    verdict = {
        (True, True): "The choice holds in whole rollouts (at least 1.05x with concurrent rollouts, within 5% alone).",
        (True, False): "A trade, not a choice that holds: more throughput with concurrent rollouts, but a single "
        f"rollout down to {worst_alone:.2f}x. The shipped configuration stays: it "
        "serves the single rollout that the Triton target above measures; where many rollouts run at once, "
        "the choice gives more throughput.",
        (False, True): "The choice does not hold in whole rollouts (it gains under 5% with concurrent rollouts): "
        "the shipped configuration stays.",
        (False, False): "The choice does not hold in whole rollouts (under 5% gained with concurrent rollouts and "
        "slower alone): the shipped configuration stays.",
    }[(gains, alone)]
    lines += ["", verdict]
    return lines
