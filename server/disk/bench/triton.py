"""The Triton path against the embedded path, same seeds and settings (a section of ``make bench``).

- latency per rollout step (batch 1) for policies ``none`` and ``disk``: embedded engine in this
  process at 1 torch thread (the CPU configuration of each Triton model), the same at the default
  thread count for reference, and Triton (gRPC stream to ``disk_rollout``, networks by BLS);
- the serving overhead per network evaluation (policy ``none``: the extra time over 200 evaluations)
  and per skipped step (policy ``disk``: what is left after the evaluations are paid);
- throughput in rollout steps per second with 1 and 4 concurrent rollouts.
"""

from __future__ import annotations

import statistics
import threading
import time

import torch

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..schemas import DiskConfig
from ..world import scene_contexts

SECTION = "triton"
POLICIES = {"none": {"policy": "none"}, "disk": {}}


def _embedded_steps(engine, model, cfg, seeds, steps):
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    out = []
    for _ in range(steps):
        t0 = time.perf_counter()
        r = engine.step(state, cfg)
        out.append((time.perf_counter() - t0, r))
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


def run(seeds=(0, 1, 2), steps=3, throughput_steps=3) -> dict:
    from ..triton.launcher import TritonServer

    loaded = load_world_model("tiny")
    model = loaded.model
    engine = RolloutEngine(model)
    default_threads = torch.get_num_threads()
    server = TritonServer.on_free_ports(env={"DISK_MODEL": "tiny"}).start(timeout=180)
    # the Triton models load the tiny model the same way (the packaged checkpoint, or random weights without it)
    weights = "random weights" if loaded.random_weights else loaded.source
    res: dict = {"latency": {}, "throughput": {}, "threads": default_threads, "weights": weights}
    try:
        url = server.grpc_url
        for settings in POLICIES.values():  # warm-up of both paths
            _triton_steps(url, settings, 0, 1)
            _embedded_steps(engine, model, DiskConfig(**settings), [0], 1)
        for name, settings in POLICIES.items():
            cfg = DiskConfig(**settings)
            rows: dict[str, list] = {
                "embedded (1 thread)": [],
                f"embedded ({default_threads} threads)": [],
                "triton": [],
            }
            for seed in seeds:  # interleaved
                torch.set_num_threads(1)
                rows["embedded (1 thread)"] += _embedded_steps(engine, model, cfg, [seed], steps)
                torch.set_num_threads(default_threads)
                rows[f"embedded ({default_threads} threads)"] += _embedded_steps(engine, model, cfg, [seed], steps)
                rows["triton"] += _triton_steps(url, settings, seed, steps)
            res["latency"][name] = rows
        for name, settings in POLICIES.items():
            cfg = DiskConfig(**settings)

            def remote(i, settings=settings):
                _triton_steps(url, settings, 100 + i, throughput_steps)

            res["throughput"][("triton", name, 1)] = _throughput(remote, 1, throughput_steps)
            res["throughput"][("triton", name, 4)] = _throughput(remote, 4, throughput_steps)
            # embedded: one rollout at a time, and four rollouts as one batch of 4 in one engine
            t0 = time.perf_counter()
            _embedded_steps(engine, model, cfg, [100], throughput_steps)
            res["throughput"][("embedded", name, 1)] = throughput_steps / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            _embedded_steps(engine, model, cfg, [100, 101, 102, 103], throughput_steps)
            res["throughput"][("embedded (batch 4)", name, 4)] = 4 * throughput_steps / (time.perf_counter() - t0)
    finally:
        server.stop()
        torch.set_num_threads(default_threads)
    return res


def _evals(item) -> float:
    r = item[1]
    if hasattr(r, "records"):
        return float(r.evaluations("trajectory")[0] + r.evaluations("vision")[0])
    return float(r.event.evaluations["trajectory"][0] + r.event.evaluations["vision"][0])


def render(res: dict, k: int = 100) -> str:
    lat = res["latency"]
    lines = [
        f"<!-- bench:{SECTION}:start -->",
        "## Triton path against the embedded path (`make bench`)",
        "",
        f"Tiny model ({res.get('weights', 'random weights')}, the same in both paths), batch 1, K = 100, CPU, same seeds and settings; Triton 2.51 from the "
        "nvidia-pytriton wheel, gRPC streaming to `disk_rollout`, networks reached by BLS `async_exec`, one "
        "torch thread per model process (the CPU configuration). Median seconds per rollout step.",
        "",
        "| policy | path | median s / rollout step | evaluations / step | server-side components (MST / TrajDiT / VisDiT / controller, ms) |",
        "|---|---|---|---|---|",
    ]
    med = {}
    for policy, rows in lat.items():
        for path, items in rows.items():
            m = statistics.median(t for t, _ in items)
            ev = statistics.fmean(_evals(x) for x in items)
            med[(policy, path)] = (m, ev)
            if path == "triton":
                tim = [x[1].event.timings for x in items]
            else:
                tim = [x[1].timings for x in items]
            comp = " / ".join(
                f"{1000 * statistics.median(t[c] for t in tim):.0f}"
                for c in ("mst_s", "trajectory_s", "vision_s", "controller_s")
            )
            lines.append(f"| {policy} | {path} | {m:.3f} | {ev:.1f} | {comp} |")
    tn, en = med[("none", "triton")][0], med[("none", "embedded (1 thread)")][0]
    per_eval = (tn - en) / (2 * k)
    td, ed = med[("disk", "triton")][0], med[("disk", "embedded (1 thread)")][0]
    ev_d = med[("disk", "triton")][1]
    skipped = 2 * k - ev_d
    per_skip = ((td - ed) - per_eval * ev_d) / skipped if skipped else float("nan")
    lines += [
        "",
        f"- serving overhead per network evaluation (policy `none`, Triton minus embedded at 1 thread, over "
        f"{2 * k} evaluations): **{1000 * per_eval:.2f} ms**",
        f"- serving overhead per skipped step (policy `disk`: Triton minus embedded, less {ev_d:.0f} evaluations "
        f"at the per-evaluation overhead, over {skipped:.0f} skipped steps): **{1000 * per_skip:.3f} ms** "
        "(a skipped step issues no request, which the tests check on Triton's own request counters; what "
        "remains is the orchestrator's per-step work in the stub process, whose controller time is in the "
        "table, and the noise of a difference of medians)",
        f"- DISK speedup on the Triton path: {tn / td:.2f}x per rollout step; embedded (1 thread): {en / ed:.2f}x",
        "",
        "| path | policy | concurrent rollouts | rollout steps / s |",
        "|---|---|---|---|",
    ]
    for (path, policy, n), v in res["throughput"].items():
        lines.append(f"| {path} | {policy} | {n} | {v:.2f} |")
    lines += [
        "",
        "Where the time goes: on the Triton path every computed diffusion step is one BLS request "
        "(request set-up, a shared-memory copy of the inputs and of the packed MST conditioning, the "
        "dynamic batcher, the stub's DLPack hand-over, the response), which is the per-evaluation overhead "
        "above; the networks themselves cost what they cost embedded. Each TrajDiT and VisDiT request also carries "
        "the packed MST conditioning of its samples (67 KB per sample for the tiny model), which a cache of it "
        "inside the network processes would save. With 4 concurrent rollouts the "
        "dynamic batcher merges their requests, and the four model processes share the 2 cores. "
        "(With torch's default 2 threads per process, OpenMP threads spinning on the oversubscribed "
        "cores made 4 concurrent rollouts about 10x slower than 1; hence one thread per model process.)",
        "",
        f"<!-- bench:{SECTION}:end -->",
        "",
    ]
    return "\n".join(lines)
