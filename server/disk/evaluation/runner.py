"""``disk eval`` (``make eval``): the paper's evaluation in miniature, on held-out scenes.

Every policy runs on the same validation scenes with the same noise seeds (all scenes of a run form
one batch; each sample keeps its own controller state):

- open-loop, teacher-forced trajectory L2 at 1 / 2 / 3 s (the paper's Table 2), mean and std;
- closed-loop rollouts: driven-path L2 against the world's own ego path, frame PSNR / SSIM against
  the world's frames, the deviation of each policy from full compute under the same noise (PSNR of
  frames, L2 of paths), a Frechet distance between generated and real frames in the feature space of
  a fixed random CNN (:class:`disk.evaluation.metrics.RandomConvFeatures`), and closed-loop driving
  scores in the spirit of NAVSIM's PDMS (:mod:`disk.world.scoring`);
- speed: network evaluations per branch, time per component, reduction against K (Table 1);
- ablations of theta, C_max, W, eps, gamma / lambda; peers at equal cost (``uniform`` at DISK's
  evaluation count, the single-branch ancestor: gate ``none`` and no seeding, and ``reuse linear``);
- a speed-quality figure with every configuration on it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..schemas import BRANCHES, DiskConfig
from ..world import Scene, stacked_context
from ..world.geometry import integrate_deltas
from .metrics import RandomConvFeatures, frechet_distance, l2_at_horizons, psnr, ssim

SECTION = "eval"


@dataclass
class EvalConfig:
    scenes: int = 4
    steps: int = 20  # closed-loop rollout steps of the main comparison
    ablation_steps: int = 10
    windows: int = 3  # open-loop windows per scene
    start: int = 9  # first frame index whose context starts the closed loop
    diffusion_steps: int = 100
    model: str = "tiny"
    checkpoint: Optional[str] = None
    seed_offset: int = 0
    ablations: bool = True
    json: Optional[str] = None
    out: Optional[str] = "BENCHMARKS.md"
    figure: Optional[str] = "docs/figures/speed_quality.png"


def val_seeds(n: int, offset: int = 0) -> list[int]:
    try:
        from ..world import split_seeds

        return list(split_seeds("val", n, offset=offset))
    except ImportError:  # older world without splits: a seed range far from training's
        return [1_000_000 + offset + i for i in range(n)]


def _scenes(seeds, size):
    return [Scene(s, image_size=size) for s in seeds]


def _context(scenes, index, t):
    frames, poses = stacked_context(scenes, index, t)
    return torch.from_numpy(frames), torch.from_numpy(poses)


@dataclass
class Run:
    """One closed-loop run of a configuration over all scenes."""

    label: str
    config: DiskConfig
    frames: np.ndarray  # [B, S, H, W, 3]
    paths: np.ndarray  # [B, S, 3] driven poses relative to the start frame
    evals: dict  # branch -> [S, B]
    timings: dict  # component -> [S]
    warmup: np.ndarray  # [S, B]
    seconds: float


def closed_loop(engine, model, scenes, config: DiskConfig, steps: int, start: int, label: str) -> Run:
    frames, poses = _context(scenes, start, model.context_frames)
    seeds = [sc.seed if hasattr(sc, "seed") else i for i, sc in enumerate(scenes)]
    state = engine.start(frames, poses, seeds)
    t0 = time.perf_counter()
    results = engine.run(state, config, steps)
    seconds = time.perf_counter() - t0
    motions = np.stack([r.trajectory[:, 0].numpy() for r in results], axis=1)  # [B, S, 3]
    return Run(
        label=label,
        config=config,
        frames=np.stack([r.frames.numpy() for r in results], axis=1),
        paths=np.stack([integrate_deltas(m) for m in motions]),
        evals={b: np.stack([r.evaluations(b).numpy() for r in results]) for b in BRANCHES},
        timings={k: [r.timings[k] for r in results] for k in results[0].timings},
        warmup=np.stack([r.warmup.numpy() for r in results]),
        seconds=seconds,
    )


def _truth(scenes, start, steps):
    paths = np.stack([sc.future_poses(start, horizon=steps) for sc in scenes])
    frames = np.stack([sc.frames(start + 1, steps) for sc in scenes])
    return paths, frames


def _scores(scenes, start, run: Run) -> dict:
    try:
        from ..world.scoring import score_path
    except ImportError:
        return {}
    rows = [score_path(sc, start, run.paths[b]) for b, sc in enumerate(scenes)]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def summarize(run: Run, truth_paths, truth_frames, reference: Optional[Run], scenes, start, k, feats) -> dict:
    l2 = np.linalg.norm(run.paths[..., :2] - truth_paths[..., :2], axis=-1)  # [B, S]
    out = {
        "label": run.label,
        "config": run.config.trace_config(),
        "evaluations_per_step": {b: float(run.evals[b].mean()) for b in BRANCHES},
        "evaluations_total_per_step": float(sum(run.evals[b].mean() for b in BRANCHES)),
        "reduction_vs_k": {b: k / float(run.evals[b].mean()) for b in BRANCHES},
        "median_ms": {c.removesuffix("_s"): 1000 * statistics.median(v) for c, v in run.timings.items()},
        "path_l2_mean_m": float(l2.mean()),
        "path_l2_final_m": float(l2[:, -1].mean()),
        "frame_psnr_db": psnr(run.frames, truth_frames),
        "frame_ssim": ssim(run.frames.reshape(-1, *run.frames.shape[2:]), truth_frames.reshape(-1, *truth_frames.shape[2:])),
        "frechet_distance": frechet_distance(feats(run.frames.reshape(-1, *run.frames.shape[2:])), feats.real),
        "warmup_per_step": run.warmup.mean(1).tolist(),
        "warmup_monotone": bool(np.all(np.diff(run.warmup, axis=0) >= 0)),
        "scores": _scores(scenes, start, run),
        "seconds": run.seconds,
    }
    if reference is not None:
        out["deviation_psnr_db"] = psnr(run.frames, reference.frames)
        out["deviation_path_l2_m"] = float(np.linalg.norm(run.paths[..., :2] - reference.paths[..., :2], axis=-1).mean())
    return out


def open_loop(engine, model, scenes, configs: dict, windows: int) -> dict:
    """Teacher-forced: one step from the true context at several start frames; L2 at 1/2/3 s."""
    t = model.context_frames
    idx = [t - 1 + 7 * w for w in range(windows)]
    windows_of = [sc for sc in scenes for _ in idx]
    frames, poses = _context(windows_of, [i for _ in scenes for i in idx], t)
    truth = np.stack([sc.future_poses(i, horizon=model.traj_len) for sc in scenes for i in idx])
    seeds = [10_000 + j for j in range(len(windows_of))]
    out = {}
    for label, cfg in configs.items():
        state = engine.start(frames, poses, seeds)
        r = engine.step(state, cfg)
        l2 = l2_at_horizons(r.trajectory.numpy(), truth)
        out[label] = {h: {"mean": float(v.mean()), "std": float(v.std())} for h, v in l2.items()}
        out[label]["evaluations"] = {b: float(r.evaluations(b).float().mean()) for b in BRANCHES}
    # the plain baseline every planner must beat: constant motion
    const = np.stack([np.cumsum(np.repeat(p[-1:], model.traj_len, 0), 0) for p in poses.numpy()])
    l2 = l2_at_horizons(const, truth)
    out["constant velocity"] = {h: {"mean": float(v.mean()), "std": float(v.std())} for h, v in l2.items()}
    return out


class _Features:
    def __init__(self, real_frames):
        self.net = RandomConvFeatures(0)
        self.real = self.net(real_frames.reshape(-1, *real_frames.shape[2:]))

    def __call__(self, frames):
        return self.net(frames)


def ablation_configs(k: int) -> dict[str, DiskConfig]:
    base = dict(diffusion_steps=k)
    cfgs = {}
    for th in (0.005, 0.01, 0.02):
        cfgs[f"theta={th}"] = DiskConfig(theta=th, **base)
    for c in (2, 4, 8):
        cfgs[f"C_max={c}"] = DiskConfig(max_skips=c, **base)
    for w in (0, 3, 5):
        cfgs[f"W={w}"] = DiskConfig(warmup=w, **base)
    for e in (1e-6, 1e-4, 1e-2):
        cfgs[f"eps={e:g}"] = DiskConfig(eps=e, **base)
    for g, lam in ((0.0, 0.0), (0.5, 1.0), (1.0, 1.0), (1.5, 1.0), (0.5, 0.0), (0.5, 2.0)):
        cfgs[f"gamma={g}, lambda={lam}"] = DiskConfig(gamma=g, lambda_=lam, **base)
    return cfgs


def evaluate(cfg: EvalConfig) -> dict:
    loaded = load_world_model(cfg.model, cfg.checkpoint)
    model = loaded.model
    engine = RolloutEngine(model)
    k = cfg.diffusion_steps
    seeds = val_seeds(cfg.scenes, cfg.seed_offset)
    scenes = _scenes(seeds, model.codec.image_size)
    for sc, s in zip(scenes, seeds):
        sc.seed = s
    t0 = time.perf_counter()
    report: dict = {
        "model": cfg.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "scenes": seeds,
        "settings": asdict(cfg),
    }
    none = DiskConfig(policy="none", diffusion_steps=k)
    disk = DiskConfig(diffusion_steps=k)
    report["open_loop"] = open_loop(engine, model, scenes, {"none": none, "disk": disk}, cfg.windows)

    truth_paths, truth_frames = _truth(scenes, cfg.start, cfg.steps)
    feats = _Features(truth_frames)
    ref = closed_loop(engine, model, scenes, none, cfg.steps, cfg.start, "none")
    main = {"none": ref, "disk": closed_loop(engine, model, scenes, disk, cfg.steps, cfg.start, "disk")}
    d_evals = {b: float(main["disk"].evals[b].mean()) for b in BRANCHES}
    n_uniform = max(1, round((d_evals["trajectory"] + d_evals["vision"]) / 2))
    peers = {
        f"uniform (N={n_uniform})": DiskConfig(policy="uniform", uniform_steps=n_uniform, diffusion_steps=k),
        "single-branch ancestor (gate none, no seeding)": DiskConfig(gate="none", gamma=0.0, lambda_=0.0, diffusion_steps=k),
        "disk, reuse linear": DiskConfig(reuse="linear", diffusion_steps=k),
    }
    for label, c in peers.items():
        main[label] = closed_loop(engine, model, scenes, c, cfg.steps, cfg.start, label)
    report["closed_loop"] = {
        label: summarize(run, truth_paths, truth_frames, None if label == "none" else ref, scenes, cfg.start, k, feats)
        for label, run in main.items()
    }
    if cfg.ablations:
        s = cfg.ablation_steps
        tp, tf = truth_paths[:, :s], truth_frames[:, :s]
        feats_a = _Features(tf)
        ref_a = closed_loop(engine, model, scenes, none, s, cfg.start, "none")
        report["ablations"] = {"none": summarize(ref_a, tp, tf, None, scenes, cfg.start, k, feats_a)}
        for label, c in ablation_configs(k).items():
            run = closed_loop(engine, model, scenes, c, s, cfg.start, label)
            report["ablations"][label] = summarize(run, tp, tf, ref_a, scenes, cfg.start, k, feats_a)
    report["seconds"] = time.perf_counter() - t0
    return report


# -- reporting ---------------------------------------------------------------------------------
def figure(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    for group, marker in (("closed_loop", "o"), ("ablations", ".")):
        for label, row in report.get(group, {}).items():
            if "deviation_psnr_db" not in row:
                continue
            x, y = row["evaluations_total_per_step"], row["deviation_psnr_db"]
            ax.scatter([x], [y], marker=marker, s=60 if marker == "o" else 25)
            ax.annotate(label, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("network evaluations per rollout step (TrajDiT + VisDiT; full compute = 200)")
    ax.set_ylabel("frame PSNR against full compute, same noise [dB]")
    ax.set_title("Speed against quality (closed loop, validation scenes)")
    ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _f(x, nd=2):
    return "-" if x is None else (f"{x:.{nd}f}" if np.isfinite(x) else "inf")


def render(report: dict, cfg: EvalConfig) -> str:
    k = cfg.diffusion_steps
    weights = "random weights" if report["random_weights"] else report["weights"]
    lines = [
        f"<!-- bench:{SECTION}:start -->",
        "## The paper's evaluation in miniature (`make eval`)",
        "",
        f"- command: `disk eval --scenes {cfg.scenes} --steps {cfg.steps}` (`make eval`); model {report['model']} ({weights}); "
        f"K = {k}; validation scenes {report['scenes']}; all policies with the same noise; "
        f"{report['seconds'] / 60:.1f} min on the project's 2-core CPU machine",
        "",
        "### Open loop (teacher-forced) trajectory L2 [m], mean +- std (Table 2)",
        "",
        "| policy | 1 s | 2 s | 3 s | TrajDiT evals |",
        "|---|---|---|---|---|",
    ]
    for label, row in report["open_loop"].items():
        cells = [f"{row[h]['mean']:.2f} +- {row[h]['std']:.2f}" for h in ("1s", "2s", "3s")]
        ev = row.get("evaluations", {}).get("trajectory")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_f(ev, 1)} |")
    lines += [
        "",
        f"### Closed loop, {cfg.steps} rollout steps: quality, driving and cost",
        "",
        "| policy | TrajDiT evals | VisDiT evals | total ms / step | path L2 [m] | frame PSNR [dB] | SSIM | FD (random CNN) | deviation from none: PSNR [dB] / path [m] | PDMS-like | NC | DAC | EP | comfort |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in report["closed_loop"].items():
        sc = r.get("scores", {})
        dev = f"{_f(r.get('deviation_psnr_db'), 1)} / {_f(r.get('deviation_path_l2_m'))}" if "deviation_psnr_db" in r else "-"
        lines.append(
            f"| {label} | {r['evaluations_per_step']['trajectory']:.1f} | {r['evaluations_per_step']['vision']:.1f} | "
            f"{r['median_ms']['total']:.0f} | {r['path_l2_mean_m']:.2f} | {r['frame_psnr_db']:.2f} | {r['frame_ssim']:.3f} | "
            f"{r['frechet_distance']:.2f} | {dev} | {_f(sc.get('pdms'))} | {_f(sc.get('no_collision'))} | "
            f"{_f(sc.get('drivable_area'))} | {_f(sc.get('progress'))} | {_f(sc.get('comfort'))} |"
        )
    cl = report["closed_loop"]
    n, d = cl["none"], cl["disk"]
    lines += [
        "",
        "Speed (Table 1, medians per rollout step): "
        + ", ".join(
            f"{c} {n['median_ms'][c]:.0f} -> {d['median_ms'][c]:.0f} ms ({n['median_ms'][c] / max(d['median_ms'][c], 1e-9):.2f}x)"
            for c in ("mst", "trajectory", "vision", "total")
        )
        + f"; evaluations reduced {d['reduction_vs_k']['trajectory']:.2f}x (TrajDiT) and {d['reduction_vs_k']['vision']:.2f}x (VisDiT) against K.",
    ]
    if "ablations" in report:
        lines += [
            "",
            f"### Ablations (closed loop, {cfg.ablation_steps} rollout steps; deviation from full compute under the same noise)",
            "",
            "| setting | TrajDiT evals | VisDiT evals | deviation PSNR [dB] | deviation path [m] | path L2 [m] | PDMS-like | warm-up per step (first .. last) | warm-up never shrinks |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for label, r in report["ablations"].items():
            w = r["warmup_per_step"]
            lines.append(
                f"| {label} | {r['evaluations_per_step']['trajectory']:.1f} | {r['evaluations_per_step']['vision']:.1f} | "
                f"{_f(r.get('deviation_psnr_db'), 1)} | {_f(r.get('deviation_path_l2_m'))} | {r['path_l2_mean_m']:.2f} | "
                f"{_f(r.get('scores', {}).get('pdms'))} | {w[0]:.1f} .. {w[-1]:.1f} | {r['warmup_monotone']} |"
            )
    if cfg.figure:
        lines += ["", f"![speed against quality]({cfg.figure})"]
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="disk eval", description="DISK against full compute on held-out scenes")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--ablation-steps", type=int, default=10)
    p.add_argument("--windows", type=int, default=3)
    p.add_argument("--diffusion-steps", type=int, default=100)
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--out", default="BENCHMARKS.md", help="benchmarks file to write the section into ('' for none)")
    p.add_argument("--figure", default="docs/figures/speed_quality.png")
    a = p.parse_args(argv)
    for name, lo, hi in (("scenes", 1, 64), ("steps", 1, 200), ("ablation_steps", 1, 200), ("windows", 1, 20), ("diffusion_steps", 1, 1000)):
        v = getattr(a, name)
        if not lo <= v <= hi:
            p.error(f"--{name.replace('_', '-')} must be in [{lo}, {hi}], got {v}")
    cfg = EvalConfig(
        scenes=a.scenes, steps=a.steps, ablation_steps=min(a.ablation_steps, a.steps), windows=a.windows,
        diffusion_steps=a.diffusion_steps, model=a.model, checkpoint=a.checkpoint, ablations=not a.no_ablations,
        json=a.json, out=a.out or None, figure=a.figure or None,
    )
    report = evaluate(cfg)
    if cfg.figure:
        figure(report, Path(cfg.figure))
    text = render(report, cfg)
    if cfg.json:
        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json).write_text(json.dumps(report, indent=1, default=float))
    if cfg.out:
        from ..bench import write_section

        write_section(Path(cfg.out), text, SECTION)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
