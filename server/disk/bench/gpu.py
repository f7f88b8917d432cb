"""``python -m disk.bench.gpu`` (``make bench-gpu``): Epona at full size on one GPU, in minutes.

Random weights at Epona's full size (nothing is downloaded), bf16 on CUDA:

- per network evaluation, at batch 1 / 4 / 8: the MST (one forward over the context window),
  TrajDiT, VisDiT and the DC-AE decoder, each beside its bf16 FLOP floor (the FLOPs are counted by
  torch's FlopCounterMode on the meta device, from the sizes alone, and divided by the card's dense
  bf16 peak) and the peak memory it took;
- one rollout step under policy ``none`` against ``disk`` on the embedded engine (K = 100);
- the same rollout steps through Triton (the ``gpu`` model configuration), when Triton starts;
- the activation memory of each evaluation computed on the meta device (the live tensors' bytes at
  their peak, in float32: an upper bound of bf16's), which gives the memory table of docs/epona.md for
  cards we do not have.

``--smoke`` runs the same code at a reduced size on the CPU in well under a minute (a test does).
Results go to a marked section of BENCHMARKS.md (``--out``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import weakref
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from ..models.epona.config import SMALL, EponaConfig
from ..models.epona.model import EponaWorldModel, build_epona_model

SECTION = "gpu"
BATCHES = (1, 4, 8)
# dense bf16 tensor-core peaks (TFLOP/s, no sparsity), from the vendors' data sheets
PEAK_TFLOPS = {
    "H200": 989.0,
    "H100 SXM": 989.0,
    "H100 PCIe": 756.0,
    "H100": 989.0,
    "L40S": 362.0,
    "A100": 312.0,
    "L4": 121.0,
}
CARDS_GB = {"L40S": 48, "H100": 80}


def card_peak(name: str) -> float | None:
    for key, v in PEAK_TFLOPS.items():
        if all(part in name for part in key.split()):
            return v
    return None


# -- counting on the meta device --------------------------------------------------------------------
class LiveBytes(TorchDispatchMode):
    """The peak of the bytes held by tensors that ops create while it is active (inputs and weights
    excluded): an activation-memory estimate of a forward, exact for the meta device's tensors."""

    def __init__(self):
        super().__init__()
        self.live: dict[int, int] = {}
        self.now = 0
        self.peak = 0

    def _free(self, key: int) -> None:
        self.now -= self.live.pop(key, 0)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                st = t.untyped_storage()
                key = st._cdata
                if key not in self.live:
                    self.live[key] = st.nbytes()
                    self.now += st.nbytes()
                    weakref.finalize(t, self._free, key)
        self.peak = max(self.peak, self.now)
        return out


def meta_inputs(cfg: EponaConfig, batch: int, device: torch.device) -> dict:
    model_tokens = cfg.total_token_size
    return {
        "latents": torch.zeros(batch, cfg.condition_frames, cfg.img_token_size, cfg.vae_emb_dim, device=device),
        "poses": torch.zeros(batch, cfg.condition_frames, 3, device=device),
        "x_traj": torch.zeros(batch, cfg.traj_len, 3, device=device),
        "x_vis": torch.zeros(batch, cfg.img_token_size, cfg.vae_emb_dim, device=device),
        "t": torch.full((batch,), 0.5, device=device),
        "ctx": torch.zeros(batch, model_tokens, cfg.n_embd, device=device),
        "pose": torch.zeros(batch, 3, device=device),
    }


def evaluations(model: EponaWorldModel, x: dict) -> dict[str, Callable[[], object]]:
    """One evaluation of each network on inputs ``x`` (as built by :func:`meta_inputs`)."""
    cond = {"ctx": x["ctx"]}
    out = {
        "MST": lambda: model.condition(x["latents"], x["poses"]),
        "TrajDiT": lambda: model.trajectory_velocity(x["x_traj"], x["t"], cond),
        "VisDiT": lambda: model.vision_velocity(x["x_vis"], x["t"], cond, x["pose"]),
    }
    if model.has_vae:
        out["DC-AE decode"] = lambda: model.codec.decode(x["x_vis"])
    return out


def count(cfg: EponaConfig, batches=BATCHES) -> dict:
    """Per network and batch: FLOPs and activation bytes of one evaluation (meta device), and the
    parameter counts."""
    meta = torch.device("meta")
    # float32 on the meta device (autocast has no meta backend): the FLOPs are those of bf16, the
    # activation bytes an upper bound of bf16's (at most twice them)
    model = EponaWorldModel(cfg, meta, torch.float32)
    res: dict = {"params": model.parameter_counts(), "flops": {}, "act_bytes": {}}
    for b in batches:
        for name, fn in evaluations(model, meta_inputs(cfg, b, meta)).items():
            with FlopCounterMode(display=False) as fc:
                fn()
            res["flops"][(name, b)] = fc.get_total_flops()
            with LiveBytes() as lb:
                fn()
            res["act_bytes"][(name, b)] = lb.peak
    return res


# -- timing on the device -----------------------------------------------------------------------------
def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def time_fn(fn, dev: torch.device, reps: int) -> dict:
    fn()  # warm-up (kernels, caches)
    _sync(dev)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(dev)
        times.append(time.perf_counter() - t0)
    peak = (torch.cuda.max_memory_allocated(dev) - base) if dev.type == "cuda" else None
    return {"ms": 1000 * statistics.median(times), "peak_bytes": peak}


def time_networks(model: EponaWorldModel, batches, reps: int, deadline: float) -> dict:
    out: dict = {}
    for b in batches:
        x = {k: v.to(model.device) for k, v in meta_inputs(model.config, b, torch.device("cpu")).items()}
        x["latents"].normal_()
        x["x_vis"].normal_()
        x["x_traj"].normal_()
        x["ctx"] = model.condition(x["latents"], x["poses"])["ctx"]
        for name, fn in evaluations(model, x).items():
            if time.perf_counter() > deadline:
                return out
            out[(name, b)] = time_fn(fn, model.device, reps)
    return out


def rollout_steps(model: EponaWorldModel, k: int, steps: int) -> dict:
    from disk_client.protocol import DiskConfig

    from ..orchestration import RolloutEngine

    engine = RolloutEngine(model)
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(1, cfg.condition_frames, cfg.img_token_size, cfg.vae_emb_dim, generator=g)
    poses = torch.zeros(1, cfg.condition_frames, 3)
    poses[..., 0] = 2.0
    out = {}
    for name, config in (
        ("none", DiskConfig(policy="none", diffusion_steps=k)),
        ("disk", DiskConfig(diffusion_steps=k)),
    ):
        state = engine.start_from_latents(latents, poses, [0])
        engine.step(state, config)  # warm-up
        results = [engine.step(state, config) for _ in range(steps)]
        out[name] = {
            "s": statistics.median(r.timings["total_s"] for r in results),
            "evals": {
                b: statistics.fmean(float(r.evaluations(b)[0]) for r in results) for b in ("trajectory", "vision")
            },
            "components_ms": {
                c: 1000 * statistics.median(r.timings[f"{c}_s"] for r in results)
                for c in ("mst", "trajectory", "vision", "decode")
            },
        }
    return out


def triton_concurrency(url: str, k: int, n: int) -> dict:
    """``n`` concurrent DISK rollouts of one step through Triton against the same ``n`` one after
    another (issue 27: the branch models batch concurrent samplings per diffusion step)."""
    from disk_client.triton import stream_rollout

    from .triton_batching import closed_loop

    def one(seed: int) -> int:
        return sum(1 for _ in stream_rollout(url, {"steps": 1, "seed": seed, "diffusion_steps": k}))

    one(0)  # the context encode and the first batch warm
    return {
        "n": n,
        "concurrent": closed_loop(one, n, 1, serial=False),
        "one after another": closed_loop(one, n, 1, serial=True),
    }


def triton_steps(
    model: EponaWorldModel, k: int, steps: int, config_name: str | None, timeout: float, concurrent: int = 8
) -> dict:
    """The same rollout steps through Triton, on a checkpoint of ``model``'s random weights; then
    ``concurrent`` rollouts at once against one after another."""
    from disk_client.triton import stream_rollout

    from ..models.epona.checkpoint import save_epona_checkpoint
    from ..triton.launcher import TritonServer

    with tempfile.TemporaryDirectory() as tmp:
        save_epona_checkpoint(model, tmp)
        env = {"DISK_MODEL": "epona", "DISK_CHECKPOINT": tmp, "DISK_DTYPE": str(model.dtype).split(".")[-1]}
        server = TritonServer.on_free_ports(env=env, model_config_name=config_name).start(timeout=timeout)
        try:
            out = {}
            for name, settings in (("none", {"policy": "none"}), ("disk", {})):
                times = []
                t0 = time.perf_counter()
                for _ in stream_rollout(
                    server.grpc_url, {"steps": steps + 1, "seed": 0, "diffusion_steps": k, **settings}
                ):
                    t1 = time.perf_counter()
                    times.append(t1 - t0)
                    t0 = t1
                out[name] = {"s": statistics.median(times[1:]) if len(times) > 1 else times[0]}
            out["concurrency"] = triton_concurrency(server.grpc_url, k, concurrent)
            return out
        finally:
            server.stop()


# -- report -----------------------------------------------------------------------------------------
def _fmt(v, spec: str, none: str = "-") -> str:
    return none if v is None else format(v, spec)


def render(res: dict, section: str = SECTION) -> str:
    peak = res["peak_tflops"]
    lines = [
        f"<!-- bench:{section}:start -->",
        "## Epona at full size on a GPU (`make bench-gpu`)"
        if not res["smoke"]
        else "## Epona at a reduced size on the CPU (`python -m disk.bench.gpu --smoke`)",
        "",
        f"- device: {res['device']}; dtype {res['dtype']}; random weights (nothing downloaded); "
        f"batch sizes {', '.join(map(str, res['batches']))}; medians of {res['reps']} evaluations",
        f"- command: `{res['command']}`; {res['wall_s']:.0f} s in all",
        "- FLOPs counted by torch's FlopCounterMode on the meta device; floor = FLOPs / "
        + (f"{peak:.0f} TFLOP/s (the card's dense bf16 peak)" if peak else "(no known peak for this device: no floor)"),
        "- parameters: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in res["params"].items()),
        "",
        "| network | batch | GFLOP / evaluation | floor ms | measured ms | measured / floor | peak memory (measured) | activations (meta, fp32) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (name, b), flops in res["flops"].items():
        m = res["timed"].get((name, b))
        floor = flops / (peak * 1e12) * 1000 if peak else None
        ms = m["ms"] if m else None
        mem = m["peak_bytes"] / 2**30 if m and m["peak_bytes"] is not None else None
        ratio = ms / floor if ms is not None and floor else None
        lines.append(
            f"| {name} | {b} | {flops / 1e9:.4g} | {_fmt(floor, '.3g')} | {_fmt(ms, '.2f', 'not run')} | "
            f"{_fmt(ratio, '.1f')}{'x' if ratio is not None else ''} | {_fmt(mem, '.2f')}{' GiB' if mem is not None else ''} | "
            f"{res['act_bytes'][(name, b)] / 2**30:.3f} GiB |"
        )
    lines += [
        "",
        f"One rollout step, batch 1, K = {res['k']} for both branches (median of {res['steps']} steps after one warm-up):",
        "",
        "| path | policy | TrajDiT evals | VisDiT evals | s / rollout step | speedup |",
        "|---|---|---|---|---|---|",
    ]
    base = res["rollout"]["none"]["s"]
    for name, r in res["rollout"].items():
        lines.append(
            f"| embedded | {name} | {r['evals']['trajectory']:.1f} | {r['evals']['vision']:.1f} | "
            f"{r['s']:.3f} | {base / r['s']:.2f}x |"
        )
    tri = res.get("triton")
    if isinstance(tri, dict):
        conc = tri.get("concurrency")
        policies = [name for name in tri if name != "concurrency"]
        for name in policies:
            r = tri[name]
            lines.append(f"| triton | {name} | | | {r['s']:.3f} | {tri['none']['s'] / r['s']:.2f}x |")
        lines += [
            "",
            "Triton against embedded per rollout step: "
            + ", ".join(f"{name} {tri[name]['s'] / res['rollout'][name]['s']:.2f}x" for name in policies),
        ]
        if conc:
            c, b = conc["concurrent"], conc["one after another"]
            ratio = c["throughput"] / b["throughput"]
            target = "" if res["smoke"] else f" (issue 27's target at 8: >= 4x, {'met' if ratio >= 4 else 'not met'})"
            lines += [
                "",
                f"{conc['n']} concurrent DISK rollouts through Triton (one step each, the branch models batching their "
                f"samplings) against the same {conc['n']} one after another: {c['throughput']:.2f} against "
                f"{b['throughput']:.2f} rollout steps / s, **{ratio:.2f}x**{target}; p50 per rollout step "
                f"{c['p50']:.2f} against {b['p50']:.2f} s.",
            ]
    else:
        lines += ["", f"Triton: not measured ({tri})."]
    lines += ["", f"<!-- bench:{section}:end -->", ""]
    return "\n".join(lines)


def memory_table(cfg: EponaConfig = EponaConfig(), batches=BATCHES) -> str:
    """The memory table of docs/epona.md: bf16 weights and the peak activations of one evaluation (meta
    device), against the memory of an L40S and an H100."""
    c = count(cfg, batches)
    weights = sum(c["params"].values()) * 2
    lines = ["| | " + " | ".join(f"batch {b}" for b in batches) + " |", "|---|" + "---|" * len(batches)]
    for name in ("MST", "TrajDiT", "VisDiT", "DC-AE decode"):
        lines.append(
            f"| {name} activations | "
            + " | ".join(f"{c['act_bytes'][(name, b)] / 2**30:.2f} GiB" for b in batches)
            + " |"
        )
    worst = {b: max(c["act_bytes"][(n, b)] for n in ("MST", "TrajDiT", "VisDiT", "DC-AE decode")) for b in batches}
    lines.append(
        "| weights (bf16) + largest | " + " | ".join(f"{(weights + worst[b]) / 2**30:.1f} GiB" for b in batches) + " |"
    )
    for card, gb in CARDS_GB.items():
        lines.append(
            f"| fits {card} ({gb} GB) | "
            + " | ".join("yes" if (weights + worst[b]) < gb * 1e9 * 0.9 else "no" for b in batches)
            + " |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m disk.bench.gpu", description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="a reduced size on the CPU (seconds)")
    p.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    p.add_argument("--out", default="BENCHMARKS.md")
    p.add_argument("--reps", type=int, default=None, help="evaluations timed per network and batch")
    p.add_argument("--steps", type=int, default=2, help="rollout steps timed per policy")
    p.add_argument("--no-triton", action="store_true", help="skip the Triton comparison")
    p.add_argument(
        "--budget-s",
        type=float,
        default=480.0,
        help="the whole run's time budget: network timings stop at half of it, Triton is skipped "
        "when less than 150 s are left",
    )
    p.add_argument("--compile", action="store_true", help="torch.compile the TrajDiT and VisDiT evaluations")
    p.add_argument("--memory-table", action="store_true", help="print the memory table of docs/epona.md and exit")
    args = p.parse_args(argv)
    if args.memory_table:
        print(memory_table())
        return 0
    t_start = time.perf_counter()
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if dev.type == "cuda" and args.smoke is False:
        torch.backends.cuda.matmul.allow_tf32 = True
    cfg = SMALL if args.smoke else EponaConfig()
    k = 10 if args.smoke else 100
    reps = args.reps or (3 if args.smoke else 10)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU"
    model = build_epona_model(cfg, dev, seed=0, compile=args.compile)
    counts = count(cfg)
    res = {
        "smoke": args.smoke,
        "device": name,
        "dtype": str(model.dtype).split(".")[-1],
        "batches": BATCHES,
        "reps": reps,
        "k": k,
        "steps": args.steps,
        "command": ("make bench-gpu" if not args.smoke else "python -m disk.bench.gpu --smoke")
        + (" --compile" if args.compile else ""),
        "peak_tflops": card_peak(name) if dev.type == "cuda" else None,
        **counts,
    }
    res["timed"] = time_networks(model, BATCHES, reps, t_start + args.budget_s / 2)
    res["rollout"] = rollout_steps(model, k, args.steps)
    left = args.budget_s - (time.perf_counter() - t_start)
    if args.no_triton:
        res["triton"] = "--no-triton"
    elif left < 150:
        res["triton"] = f"skipped: {left:.0f} s of the {args.budget_s:.0f} s budget left"
    else:
        try:
            res["triton"] = triton_steps(
                # on the CPU the default configs: configs/cpu.pbtxt warms up on the tiny model's shapes
                model,
                k,
                args.steps,
                "gpu" if dev.type == "cuda" else None,
                timeout=left - 60,
                concurrent=2 if args.smoke else 8,
            )
        except Exception as e:  # a benchmark reports what it could not measure
            res["triton"] = f"{type(e).__name__}: {e}"
    res["wall_s"] = time.perf_counter() - t_start
    section = SECTION if not args.smoke else SECTION + "-smoke"
    text = render(res, section)
    from ..reporting import write_section

    write_section(Path(args.out), text, section, command=res["command"])
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
