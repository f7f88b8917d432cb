"""``python -m disk.bench`` (``make bench``): the cost of DISK against full compute, side by side.

On the tiny model, policy ``none`` and ``disk`` (hold and linear reuse) run interleaved in one
process, same seeds, same noise: network evaluations per branch, time per component per rollout
step (medians), wall-clock speedup against the evaluation reduction, and the controller's own
overhead as a share of a rollout step. The analytic backend adds the error against its exact
answer at the same settings. Results go to a marked section of ``BENCHMARKS.md``, so that other
benchmarks (Triton, gateway, evaluation) keep their own sections in the same file.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from disk_client.protocol import DiskConfig

from ..models import load_world_model
from ..models.analytic import AnalyticWorldModel
from ..models.poses import normalize_poses
from ..orchestration import RolloutEngine
from ..orchestration.rollout import initial_noise
from ..reporting import machine, write_section
from ..world import scene_contexts
from . import triton as triton_bench
from . import triton_render

SECTION = "core"
COMPONENTS = ("mst", "trajectory", "vision", "decode", "controller", "total")


def contexts(model, seeds):
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    return torch.from_numpy(frames), torch.from_numpy(poses)


def run_policy(engine, model, config, seed, steps):
    frames, poses = contexts(model, [seed])
    state = engine.start(frames, poses, [seed])
    return [engine.step(state, config) for _ in range(steps)]


def measure(model, configs: dict[str, DiskConfig], seeds, steps) -> dict[str, list]:
    engine = RolloutEngine(model)
    # warm-up: one rollout step of each configuration
    for cfg in configs.values():
        run_policy(engine, model, cfg, seeds[0], 1)
    out: dict[str, list] = {name: [] for name in configs}
    for seed in seeds:  # interleaved, so drift of the machine hits every policy alike
        for name, cfg in configs.items():
            out[name].extend(run_policy(engine, model, cfg, seed, steps))
    return out


def stats(results) -> dict:
    k = results[0].records["trajectory"].decisions.shape[0]
    ms = {c: 1000 * statistics.median(r.timings[f"{c}_s"] for r in results) for c in COMPONENTS}
    evals = {b: statistics.fmean(float(r.evaluations(b)[0]) for r in results) for b in ("trajectory", "vision")}
    share = statistics.median(r.timings["controller_s"] / r.timings["total_s"] for r in results)
    return {"k": k, "ms": ms, "evals": evals, "controller_share": share, "n": len(results)}


def analytic_errors(seeds, steps) -> dict:
    """Error against the exact answer of the analytic backend, per policy (rollout step 0 of each
    seed; the later steps condition on the sampled outputs, so only step 0 has one exact answer)."""
    model = load_world_model("analytic").model
    engine = RolloutEngine(model)
    rows = {}
    for name, cfg in {
        "none": DiskConfig(policy="none"),
        "disk": DiskConfig(),
        "disk, reuse linear": DiskConfig(reuse="linear"),
    }.items():
        errs, evals, times = [], [], []
        for seed in seeds:
            frames, poses = contexts(model, [seed])
            state = engine.start(frames, poses, [seed])
            cond = model.condition(state.latents, state.poses)
            res = engine.step(state, cfg)
            pose = normalize_poses(res.trajectory[:, 0])  # the pose VisDiT was conditioned on
            noise = initial_noise(seed, 0, "vision", model.vision_shape).unsqueeze(0)
            assert isinstance(model, AnalyticWorldModel)
            exact = model.exact_vision(noise, cond, pose)
            errs.append(float((res.latents - exact).abs().mean()))
            evals.append(float(res.evaluations("vision")[0]))
            t0 = time.perf_counter()
            for _ in range(steps):
                engine.step(state, cfg)
            times.append((time.perf_counter() - t0) / steps)
        rows[name] = {
            "error": statistics.fmean(errs),
            "evals": statistics.fmean(evals),
            "ms": 1000 * statistics.median(times),
        }
    return rows


def render(core: dict[str, dict], analytic: dict, meta: dict) -> str:
    base = core["none"]
    k = base["k"]
    lines = [
        f"<!-- bench:{SECTION}:start -->",
        "## DISK against full compute on the embedded engine (`make bench`)",
        "",
        f"- machine: {meta['machine']}",
        f"- command: `{meta['command']}`",
        f"- model: tiny ({meta['weights']}), batch 1, float32 on CPU, K = {k} for both branches, "
        f"seeds {meta['seeds']}, {meta['steps']} closed-loop rollout steps per seed and policy "
        f"({base['n']} rollout steps per policy), policies interleaved in one process, same noise",
        "- medians per rollout step",
        "",
        "| policy | TrajDiT evals | VisDiT evals | MST ms | TrajDiT ms | VisDiT ms | decode ms | controller ms | total ms | speedup (wall) | evaluation reduction | controller share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    base_evals = base["evals"]["trajectory"] + base["evals"]["vision"]
    for name, s in core.items():
        ev = s["evals"]["trajectory"] + s["evals"]["vision"]
        ms = s["ms"]
        lines.append(
            f"| {name} | {s['evals']['trajectory']:.1f} | {s['evals']['vision']:.1f} | {ms['mst']:.1f} | "
            f"{ms['trajectory']:.1f} | {ms['vision']:.1f} | {ms['decode']:.2f} | {ms['controller']:.2f} | "
            f"{ms['total']:.1f} | {base['ms']['total'] / ms['total']:.2f}x | {base_evals / ev:.2f}x | "
            f"{100 * s['controller_share']:.2f}% |"
        )
    d = core["disk"]
    lines += [
        "",
        "Per branch (policy `disk` against `none`): "
        f"TrajDiT {base['ms']['trajectory'] / d['ms']['trajectory']:.2f}x faster for "
        f"{base['evals']['trajectory'] / d['evals']['trajectory']:.2f}x fewer evaluations, "
        f"VisDiT {base['ms']['vision'] / d['ms']['vision']:.2f}x faster for "
        f"{base['evals']['vision'] / d['evals']['vision']:.2f}x fewer evaluations. "
        f"One evaluation costs {base['ms']['trajectory'] / k:.2f} ms (TrajDiT) and "
        f"{base['ms']['vision'] / k:.2f} ms (VisDiT) at batch 1.",
        "",
        "The controller share is the time spent in the controller itself (flags, decisions, diffs, "
        "caching and reuse) over the whole rollout step. "
        + (
            "With random weights the skip pattern is that of an untrained network and says nothing "
            "about quality; the trained checkpoint changes the evaluation counts, not the cost per evaluation."
            if meta["random_weights"]
            else ""
        ),
        "",
        "### Analytic backend: error against the exact answer (vision latent of rollout step 0)",
        "",
        "| policy | VisDiT evals | mean abs error vs exact | ms per rollout step |",
        "|---|---|---|---|",
    ]
    for name, r in analytic.items():
        lines.append(f"| {name} | {r['evals']:.1f} | {r['error']:.5f} | {r['ms']:.2f} |")
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m disk.bench", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="BENCHMARKS.md")
    p.add_argument("--seeds", type=int, default=3, help="world/noise seeds 0..N-1")
    p.add_argument("--steps", type=int, default=4, help="rollout steps per seed and policy")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--skip-triton", action="store_true", help="only the embedded-engine section")
    p.add_argument("--only-triton", action="store_true", help="only the Triton section")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.only_triton:
        bench_core(args)
    if not args.skip_triton:
        text = triton_render.render(triton_bench.run())
        write_section(Path(args.out), text, triton_bench.SECTION, command=command(args))
        print(text)
    return 0


def command(args) -> str:
    """The command line as its sections state it (the flags that change what is measured)."""
    return (
        "make bench  (python -m disk.bench --out BENCHMARKS.md"
        + (f" --seeds {args.seeds}" if args.seeds != 3 else "")
        + (f" --steps {args.steps}" if args.steps != 4 else "")
        + (f" --threads {args.threads}" if args.threads else "")
        + (" --skip-triton" if args.skip_triton else "")
        + (" --only-triton" if args.only_triton else "")
        + ")"
    )


def bench_core(args) -> None:
    loaded = load_world_model("tiny")
    seeds = list(range(args.seeds))
    configs = {
        "none": DiskConfig(policy="none"),
        "disk": DiskConfig(),
        "disk, reuse linear": DiskConfig(reuse="linear"),
    }
    results = measure(loaded.model, configs, seeds, args.steps)
    core = {name: stats(r) for name, r in results.items()}
    analytic = analytic_errors(seeds, args.steps)
    meta = {
        "machine": machine(),
        "command": command(args),
        "weights": "random weights" if loaded.random_weights else loaded.source,
        "random_weights": loaded.random_weights,
        "seeds": seeds,
        "steps": args.steps,
    }
    text = render(core, analytic, meta)
    write_section(Path(args.out), text, SECTION, command=meta["command"])
    print(text)


if __name__ == "__main__":
    raise SystemExit(main())
