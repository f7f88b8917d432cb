"""``disk eval`` (``make eval``): an evaluation that can tell policies apart, on held-out scenes.

Everything runs on validation scenes (seeds from 1 000 000 on, never trained on) with the world
model that :func:`disk.models.load_world_model` gives (or ``--checkpoint``); every figure carries a
95% bootstrap confidence interval over its units (scenes or windows, :mod:`.stats`), and where two
policies share the noise their difference is bootstrapped paired.

1. **Targets** (issue 10, item 2), each beside its baseline, with whether it is met:
   open loop (teacher-forced, one rollout step from the true context, policy ``none``, on
   ``scenes x windows`` windows): next-frame PSNR against copying the last frame, trajectory L2 at
   1 / 2 / 3 s against constant velocity; closed loop (``steps`` rollout steps under ``none`` on
   every scene): the PDMS-like terms beside a constant-velocity driver, and a patch-seam ratio of
   the generated frames beside the world's own frames.
2. **Pareto comparison**: closed-loop rollouts of ``pareto_steps`` steps under ``uniform`` (a sweep
   of N, hold and linear), DISK (theta x C_max x reuse), the single-branch ancestor (gate ``none``,
   no seeding: gamma = lambda = 0) and the gate variants, each against full compute under the same
   noise: frame PSNR and trajectory L2 of every rollout step, against the network evaluations per
   branch; the settings on the front are computed.
3. **The gate, examined**: the gate variants beside the paper's, paired; which rule ends the skip
   runs (the second-order test or the C_max cap) under hold and linear.

``disk eval --quick`` runs the same plan on a few scenes and steps (the tests run it);
``disk eval --estimate`` prints the plan and its estimated running time without running it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..reporting import stamp, write_section
from ..world import make_scenes
from .loops import closed_loop, open_loop
from .pareto import gate_analysis, pareto
from .plan import QUICK, SECTION, EvalConfig, build_plan, measure_costs, pareto_specs, print_estimate, val_seeds
from .report import figure, render, result_command
from .running import Runner


def evaluate(cfg: EvalConfig, progress: bool | None = None, estimate_only: bool = False) -> dict:
    t_start = time.perf_counter()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    loaded = load_world_model(cfg.model, cfg.checkpoint, cfg.device)
    model = loaded.model
    engine = RolloutEngine(model)
    k = cfg.diffusion_steps
    specs = pareto_specs(cfg)
    plan = build_plan(cfg, specs)
    costs = measure_costs(engine, model, min(cfg.batch, cfg.scenes * cfg.windows), k)
    est = plan.seconds(costs)
    report: dict = {
        "provenance": stamp(),
        "model": cfg.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "settings": {k_: (list(v) if isinstance(v, tuple) else v) for k_, v in asdict(cfg).items()},
        "machine": machine(),
        "costs": asdict(costs),
        "estimate_s": est,
        "plan": [
            {"label": r[0], "samples": r[1], "steps": r[2], "estimate_s": r[2] * costs.step(r[1], r[3], r[4])}
            for r in plan.runs
        ],
    }
    report["estimate_idle_s"] = est * costs.idle_factor
    print(
        f"disk eval: {len(plan.runs)} runs, estimated {est / 60:.1f} min at the machine's load now "
        f"(this process got {100 * costs.cpu_share:.0f}% of a core while timing; on an idle machine about "
        f"{report['estimate_idle_s'] / 60:.1f} min) "
        f"(measured: VisDiT {1000 * costs.vision_s:.1f} ms, TrajDiT {1000 * costs.trajectory_s:.2f} ms, "
        f"MST {1000 * costs.mst_s:.1f} ms per sample and call)",
        file=sys.stderr,
        flush=True,
    )
    if estimate_only:
        return report
    if progress is None:
        progress = sys.stderr.isatty()
    from tqdm import tqdm

    bar = tqdm(
        total=round(est, 1),
        unit="s",
        desc="disk eval (estimated seconds)",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} est. s [{elapsed}<{remaining}{postfix}]",
    )
    run = Runner(cfg, engine, model, costs, bar)
    seeds = val_seeds(cfg.scenes, cfg.seed_offset)
    scenes = make_scenes(seeds, image_size=model.codec.image_size)
    report["scenes"] = seeds
    report["open_loop"] = open_loop(cfg, run, model, scenes)
    report["closed_loop"], ref = closed_loop(cfg, run, model, scenes)
    report["pareto"] = pareto(cfg, run, model, scenes, specs, ref)
    report["gate"] = gate_analysis(cfg, report["pareto"])
    bar.close()
    report["seconds"] = time.perf_counter() - t_start
    return report


def machine() -> dict:
    return {
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


LIMITS = (
    ("scenes", 1, 1000),
    ("windows", 1, 16),
    ("steps", 1, 200),
    ("pareto_steps", 1, 200),
    ("diffusion_steps", 2, 1000),
    ("batch", 1, 1024),
)


def make_parser() -> argparse.ArgumentParser:
    """The flags of ``disk eval``."""
    p = argparse.ArgumentParser(
        prog="disk eval", description="policies against full compute on held-out scenes, with confidence intervals"
    )
    d = EvalConfig()
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a small run of the same plan ({', '.join(f'{k}={v}' for k, v in QUICK.items())})",
    )
    p.add_argument("--estimate", action="store_true", help="print the plan's estimated running time and stop")
    p.add_argument("--scenes", type=int, default=None, help=f"validation scenes (default {d.scenes})")
    p.add_argument("--windows", type=int, default=None, help=f"open-loop windows per scene (default {d.windows})")
    p.add_argument(
        "--steps", type=int, default=None, help=f"closed-loop rollout steps under none and disk (default {d.steps})"
    )
    p.add_argument(
        "--pareto-steps",
        type=int,
        default=None,
        help=f"closed-loop rollout steps of each Pareto setting (default {d.pareto_steps})",
    )
    p.add_argument("--diffusion-steps", type=int, default=None, help=f"K (default {d.diffusion_steps})")
    p.add_argument("--ablations", action="store_true", help="also W, eps and gamma / lambda ablations")
    p.add_argument("--batch", type=int, default=d.batch, help="samples per engine batch")
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default torch's)")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--out", default="BENCHMARKS.md", help="benchmarks file to write the section into ('' for none)")
    p.add_argument(
        "--figure", default=d.figure, help="where the Pareto figure goes ('' for none; --out does not decide it)"
    )
    p.add_argument(
        "--render",
        default=None,
        metavar="FILE",
        help="only re-render the section and figure from a report saved with --json",
    )
    return p


def rerender(p: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    """``--render FILE``: the section and figure again from a saved report, nothing run."""
    try:
        report = json.loads(Path(a.render).read_text())
        saved: dict[str, Any] = {k_: (tuple(v) if isinstance(v, list) else v) for k_, v in report["settings"].items()}
        cfg = EvalConfig(**saved)
    except (OSError, ValueError, KeyError, TypeError) as e:
        p.error(f"--render: cannot read the report {a.render}: {e}")
    cfg = replace(cfg, out=a.out or None, figure=a.figure or None)
    if cfg.figure:
        figure(report, Path(cfg.figure))
    text = render(report, cfg)
    if cfg.out:
        # a report saved before reports carried their provenance: its date and commit are unknown
        taken = report.get("provenance", {})
        write_section(Path(cfg.out), text, SECTION, command=result_command(cfg.command), taken=taken)
    print(text)
    return 0


def config_from(p: argparse.ArgumentParser, a: argparse.Namespace, argv: list[str]) -> EvalConfig:
    """The run's settings from the flags (QUICK's under ``--quick``), each checked against its limits."""
    base = EvalConfig(**QUICK) if a.quick else EvalConfig()
    over = {
        n: getattr(a, n)
        for n in ("scenes", "windows", "steps", "pareto_steps", "diffusion_steps")
        if getattr(a, n) is not None
    }
    cfg = replace(base, **over)
    for name, lo, hi in LIMITS:
        v = getattr(cfg, name) if name != "batch" else a.batch
        if not lo <= v <= hi:
            p.error(f"--{name.replace('_', '-')} must be in [{lo}, {hi}], got {v}")
    if cfg.pareto_steps > cfg.steps:
        p.error(
            f"--pareto-steps must be <= --steps ({cfg.steps}): the reference is the first steps of the none run, got {cfg.pareto_steps}"
        )
    if a.threads is not None and not 1 <= a.threads <= 256:
        p.error(f"--threads must be in [1, 256], got {a.threads}")
    if a.checkpoint is not None and not Path(a.checkpoint).is_file():
        p.error(f"--checkpoint: no such file: {a.checkpoint}")
    return replace(
        cfg,
        ablations=a.ablations,
        batch=a.batch,
        model=a.model,
        checkpoint=a.checkpoint,
        device=a.device,
        threads=a.threads,
        json=a.json,
        out=a.out or None,
        figure=a.figure or None,
        quick=a.quick,
        command=" ".join(["disk eval", *argv]),
    )


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = make_parser()
    a = p.parse_args(argv)
    if a.render:
        return rerender(p, a)
    cfg = config_from(p, a, argv)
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
        Path(cfg.json).write_text(json.dumps(report, indent=1, default=_json_default))
    if cfg.out:
        write_section(Path(cfg.out), text, SECTION, command=result_command(cfg.command), taken=report["provenance"])
    print(text)
    print(
        f"disk eval: done in {(time.perf_counter() - t0) / 60:.1f} min (estimated {report['estimate_s'] / 60:.1f} min)",
        file=sys.stderr,
    )
    return 0


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


if __name__ == "__main__":
    raise SystemExit(main())
