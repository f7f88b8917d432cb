"""``disk eval-policies`` (``make eval-policies``): the step policies compared against full compute.

Every policy runs closed loop on the same validation scenes (seeds from 1 000 000 on) with the same
noise; the reference is policy ``none`` (every diffusion step computed) and every paired interval is
taken against DISK's defaults. What runs is :func:`~.policy_plan.policy_specs` (one
:class:`~.policy_plan.PolicySpec` per row: label, family, the :class:`~disk_client.protocol.DiskConfig`
settings) on the grid of :class:`~.policy_plan.PolicyEvalConfig`; a policy the protocol names but the
engine does not run yet (its settings do not validate, or its rollout raises ``NotImplementedError``,
``ValueError`` or, from today's controller, ``AssertionError``) is reported ``unavailable: <why>`` and
the rest still runs (:mod:`.policy_runs`; the targets: :mod:`.policy_targets`).

Per setting: the deviation from full compute per scene (frame PSNR of the mean frame MSE over the
rollout steps, "exact" where the frames are identical; trajectory L2 in m), the network
evaluations and probes per branch, the wall time per rollout step and per branch beside the
evaluation reduction, and paired bootstrap intervals of the PSNR difference and the trajectory
deviation ratio against DISK's defaults. Then the Pareto front of each branch, a K-scaling study
(a few policies at several K, each against full compute at its own K) and the targets.

``--quick`` runs the same plan small (the test runs it); ``--estimate`` prints the plan's estimated
running time from the networks timed on this machine and stops.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from ..models import load_world_model
from ..reporting import stamp, write_section
from .plan import Costs, EvalConfig, measure_costs, print_estimate, val_seeds
from .policies_report import figure, render
from .policy_plan import QUICK, SECTION, PolicyEvalConfig, build_plan, policy_specs
from .policy_runs import Outcome, ProbingEngine, compare, scaling, scene_context
from .policy_targets import targets
from .report import result_command
from .runner import machine
from .running import Runner


def evaluate(cfg: PolicyEvalConfig, progress: bool | None = None, estimate_only: bool = False) -> dict:
    t_start = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    loaded = load_world_model(cfg.model, cfg.checkpoint, cfg.device)
    model = loaded.model
    engine = ProbingEngine(model)
    specs = policy_specs(cfg)
    plan = build_plan(cfg, specs)
    costs: Costs = measure_costs(engine, model, min(cfg.batch, cfg.scenes), cfg.diffusion_steps)
    engine.probes.clear()
    est = plan.seconds(costs)
    report: dict = {
        "provenance": stamp(),
        "model": cfg.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "settings": asdict(cfg),
        "machine": machine(),
        "costs": asdict(costs),
        "estimate_s": est,
        "estimate_idle_s": est * costs.idle_factor,
        "plan": [
            {"label": r[0], "samples": r[1], "steps": r[2], "estimate_s": r[2] * costs.step(r[1], r[3], r[4])}
            for r in plan.runs
        ],
    }
    print(
        f"disk eval-policies: {len(plan.runs)} runs, estimated {est / 60:.1f} min at the machine's load now "
        f"(about {report['estimate_idle_s'] / 60:.1f} min on an idle machine; measured: VisDiT "
        f"{1000 * costs.vision_s:.1f} ms, TrajDiT {1000 * costs.trajectory_s:.2f} ms per sample and evaluation)",
        file=sys.stderr,
        flush=True,
    )
    if estimate_only:
        return report
    from tqdm import tqdm

    bar = tqdm(
        total=round(est, 1),
        unit="s",
        desc="disk eval-policies (estimated seconds)",
        file=sys.stderr,
        disable=not (sys.stderr.isatty() if progress is None else progress),
        dynamic_ncols=True,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} est. s [{elapsed}<{remaining}{postfix}]",
    )
    runner = Runner(EvalConfig(batch=cfg.batch, device=cfg.device), engine, model, costs, bar)
    seeds = val_seeds(cfg.scenes, cfg.seed_offset)
    report["scenes"] = seeds
    done: dict[str, Outcome | str] = {}
    report["comparison"] = compare(cfg, runner, engine, scene_context(engine, seeds, cfg.batch), specs, done)
    report["scaling"] = scaling(cfg, runner, engine, done)
    report["targets"] = targets(cfg, report["comparison"])
    bar.close()
    report["seconds"] = time.perf_counter() - t_start
    return report


def finite(o):
    """The report as strict JSON: an infinite or undefined figure becomes null."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite(v) for v in o]
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return finite(o.item())
    if isinstance(o, np.ndarray):
        return finite(o.tolist())
    return o


LIMITS = (
    ("scenes", 1, 1000),
    ("steps", 1, 200),
    ("diffusion_steps", 2, 1000),
    ("batch", 1, 1024),
    ("scaling_scenes", 1, 1000),
)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    d = PolicyEvalConfig()
    p = argparse.ArgumentParser(
        prog="disk eval-policies",
        description="the step policies against full compute and DISK's defaults on held-out scenes, closed loop",
    )
    quick = ", ".join(f"{k}={v}" for k, v in QUICK.items() if k != "thresholds")
    p.add_argument("--quick", action="store_true", help=f"a small run of the same plan ({quick}, one threshold each)")
    p.add_argument("--estimate", action="store_true", help="print the plan's estimated running time and stop")
    p.add_argument("--scenes", type=int, default=None, help=f"validation scenes (default {d.scenes})")
    p.add_argument("--steps", type=int, default=None, help=f"closed-loop rollout steps per setting (default {d.steps})")
    p.add_argument("--diffusion-steps", type=int, default=None, help=f"K (default {d.diffusion_steps})")
    p.add_argument(
        "--scaling-scenes", type=int, default=None, help=f"scenes of the K-scaling study (default {d.scaling_scenes})"
    )
    p.add_argument("--batch", type=int, default=None, help=f"samples per engine batch (default {d.batch})")
    p.add_argument("--model", choices=["tiny", "analytic"], default=d.model)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--device", default=d.device)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default torch's)")
    p.add_argument("--json", default=None, metavar="FILE", help="the whole report as JSON")
    p.add_argument("--out", default="BENCHMARKS.md", help="benchmarks file to write the section into ('' for none)")
    p.add_argument("--figure", default=d.figure, help="where the Pareto figure goes ('' for none)")
    a = p.parse_args(argv)
    cfg = PolicyEvalConfig(**QUICK) if a.quick else PolicyEvalConfig()
    names = ("scenes", "steps", "diffusion_steps", "scaling_scenes", "batch")
    cfg = replace(cfg, **{n: getattr(a, n) for n in names if getattr(a, n) is not None})
    for name, lo, hi in LIMITS:
        if not lo <= getattr(cfg, name) <= hi:
            p.error(f"--{name.replace('_', '-')} must be in [{lo}, {hi}], got {getattr(cfg, name)}")
    if a.threads is not None and not 1 <= a.threads <= 256:
        p.error(f"--threads must be in [1, 256], got {a.threads}")
    if a.checkpoint is not None and not Path(a.checkpoint).is_file():
        p.error(f"--checkpoint: no such file: {a.checkpoint}")
    cfg = replace(
        cfg,
        model=a.model,
        checkpoint=a.checkpoint,
        device=a.device,
        threads=a.threads,
        json=a.json,
        out=a.out or None,
        figure=a.figure or None,
        quick=a.quick,
        command=" ".join(["disk eval-policies", *argv]),
    )
    t0 = time.perf_counter()
    report = evaluate(cfg, estimate_only=a.estimate)
    if a.estimate:
        print_estimate(report)
        return 0
    if cfg.figure:
        figure(report, Path(cfg.figure))
    text = render(report, cfg)
    if cfg.json:
        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json).write_text(json.dumps(finite(report), indent=1, allow_nan=False))
    if cfg.out:
        write_section(Path(cfg.out), text, SECTION, command=result_command(cfg.command), taken=report["provenance"])
    print(text)
    print(
        f"disk eval-policies: done in {(time.perf_counter() - t0) / 60:.1f} min "
        f"(estimated {report['estimate_s'] / 60:.1f} min)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
