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
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..schemas import BRANCHES, DiskConfig
from ..world import make_scenes, stacked_context
from ..world.geometry import compose, integrate_deltas
from . import stats
from .metrics import l2_at_horizons

SECTION = "eval"
PAPER_GATE = "trajectory_to_vision"
GATE_VARIANTS = ("none", "trajectory_to_vision_warmup_stall", "trajectory_to_vision_cap")

# the targets of issue 10, item 2
TARGET_PSNR_GAIN_DB = 1.5  # next-frame PSNR >= copy-last + 1.5 dB
TARGET_L2_1S_RATIO = 1.2  # L2 at 1 s within 1.2x of constant velocity
TARGET_SCORES = {"no_collision": 0.9, "drivable_area": 0.9, "progress": 0.8, "comfort": 0.5}
SEAM_MARGIN = 1.10  # "no visible seams": boundary steps at most 10% above the world's own frames'


@dataclass
class EvalConfig:
    scenes: int = 16
    windows: int = 4  # open-loop windows per scene
    steps: int = 20  # closed-loop rollout steps under none (targets) and disk
    pareto_steps: int = 4  # closed-loop rollout steps of every Pareto configuration
    diffusion_steps: int = 100
    uniform_fractions: tuple = (0.1, 0.25, 0.5)  # uniform N = fraction x K
    thetas: tuple = (0.005, 0.01, 0.03)
    max_skips: tuple = (4, 8)
    ablations: bool = False  # W, eps and gamma / lambda ablations (theta and C_max are in the grid)
    batch: int = 16  # samples per engine batch
    model: str = "tiny"
    checkpoint: Optional[str] = None
    device: str = "cpu"
    threads: Optional[int] = None
    seed_offset: int = 0
    resamples: int = stats.RESAMPLES
    json: Optional[str] = None
    out: Optional[str] = "BENCHMARKS.md"
    figure: Optional[str] = "docs/figures/pareto.png"
    command: str = "disk eval"
    quick: bool = False

    @property
    def uniform_ns(self) -> list[int]:
        k = self.diffusion_steps
        return sorted({min(k, max(1, round(f * k))) for f in self.uniform_fractions})


QUICK = dict(scenes=2, windows=2, steps=3, pareto_steps=2, diffusion_steps=30, resamples=500,
             uniform_fractions=(0.2, 0.5), thetas=(0.01, 0.03), max_skips=(4, 8))


def val_seeds(n: int, offset: int = 0) -> list[int]:
    from ..world import split_seeds

    return list(split_seeds("val", n, offset=offset))


# -- the plan ----------------------------------------------------------------------------------
@dataclass
class Spec:
    """One closed-loop configuration of the Pareto comparison."""

    label: str
    family: str  # uniform | disk | ancestor | gate | ablation
    config: DiskConfig


def pareto_specs(cfg: EvalConfig) -> list[Spec]:
    k = cfg.diffusion_steps
    base = dict(diffusion_steps=k)
    specs = []
    for reuse in ("hold", "linear"):
        for n in cfg.uniform_ns:
            specs.append(Spec(f"uniform N={n}, {reuse}", "uniform", DiskConfig(policy="uniform", uniform_steps=n, reuse=reuse, **base)))
    for reuse in ("hold", "linear"):
        for c in cfg.max_skips:
            for th in cfg.thetas:
                specs.append(Spec(f"disk theta={th:g} C_max={c}, {reuse}", "disk", DiskConfig(theta=th, max_skips=c, reuse=reuse, **base)))
    for reuse in ("hold", "linear"):
        specs.append(Spec(f"ancestor (gate none, no seeding), {reuse}", "ancestor", DiskConfig(gate="none", gamma=0.0, lambda_=0.0, reuse=reuse, **base)))
    # the gate variants at the default theta and C_max, and gate none across theta (equal-cost curve)
    d = DiskConfig()
    for reuse in ("hold", "linear"):
        for gate in GATE_VARIANTS:
            specs.append(Spec(gate_label(gate, d.theta, d.max_skips, reuse), "gate", DiskConfig(gate=gate, reuse=reuse, **base)))
    for th in cfg.thetas:
        if th != d.theta:
            specs.append(Spec(gate_label("none", th, d.max_skips, "hold"), "gate", DiskConfig(gate="none", theta=th, **base)))
    if cfg.ablations:
        for w in (0, 5):
            specs.append(Spec(f"W={w}", "ablation", DiskConfig(warmup=w, **base)))
        for e in (1e-4, 1e-2):
            specs.append(Spec(f"eps={e:g}", "ablation", DiskConfig(eps=e, **base)))
        for g, lam in ((0.0, 0.0), (1.0, 1.0), (1.5, 1.0), (0.5, 2.0)):
            specs.append(Spec(f"gamma={g}, lambda={lam}", "ablation", DiskConfig(gamma=g, lambda_=lam, **base)))
    return specs


def gate_label(gate: str, theta: float, c: int, reuse: str) -> str:
    return f"disk gate {gate} theta={theta:g} C_max={c}, {reuse}"


def disk_label(theta: float, c: int, reuse: str) -> str:
    return f"disk theta={theta:g} C_max={c}, {reuse}"


# -- the cost model: network time per evaluation, measured on this machine -----------------------
@dataclass
class Costs:
    mst_s: float  # one MST forward of a batch of `batch`, per sample
    trajectory_s: float  # one TrajDiT evaluation, per sample
    vision_s: float  # one VisDiT evaluation, per sample
    step_overhead_s: float  # controller, decode, sliding window per rollout step and sample
    batch: int
    cpu_share: float = 1.0  # CPU seconds this process got per wall second while timing (up to its threads)
    threads: int = 1

    @property
    def idle_factor(self) -> float:
        """Wall time on an idle machine per wall second measured now (the CPU time the work needs,
        spread over the threads: a lower bound where the threads do not scale)."""
        return min(1.0, self.cpu_share / max(1, self.threads))

    def step(self, n: int, evals_t: float, evals_v: float) -> float:
        return n * (self.mst_s + evals_t * self.trajectory_s + evals_v * self.vision_s + self.step_overhead_s)


def measure_costs(engine: RolloutEngine, model, batch: int, k: int) -> Costs:
    """Time the three networks on a batch (a few repeats, the median) and one DISK rollout step."""
    import statistics

    b = batch
    lat = torch.zeros(b, model.context_frames, *model.vision_shape, device=engine.device)
    poses = torch.zeros(b, model.context_frames, 3, device=engine.device)
    poses[..., 0] = 1.5
    with torch.no_grad():
        cond = model.condition(lat, poses)
        xt = torch.randn(b, *model.trajectory_shape, device=engine.device)
        xv = torch.randn(b, *model.vision_shape, device=engine.device)
        t = torch.full((b,), 0.5, device=engine.device)
        pose = torch.zeros(b, 3, device=engine.device)

        clocks = {"wall": 0.0, "cpu": 0.0}

        def timed(fn, reps=3):
            out = []
            for _ in range(reps):
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                if engine.device.type == "cuda":
                    torch.cuda.synchronize(engine.device)
                out.append(time.perf_counter() - t0)
                clocks["wall"] += out[-1]
                clocks["cpu"] += time.process_time() - c0
            return statistics.median(out) / b

        fn_v = lambda: model.vision_velocity(xv, t, cond, pose)  # noqa: E731
        fn_v()  # warm up
        mst = timed(lambda: model.condition(lat, poses))
        traj = timed(lambda: model.trajectory_velocity(xt, t, cond))
        vis = timed(fn_v)
    # the controller's own share: about 2 K decisions per rollout step, measured on the real loop
    from ..orchestration.controller import BranchController

    ctrl = BranchController(DiskConfig(diffusion_steps=k), torch.full((b,), 3), torch.full((b,), 0.01, dtype=torch.float64), b)
    t0 = time.perf_counter()
    x = torch.zeros(b, 4)
    for i in range(k):
        ctrl.decide(i)
        ctrl.observe(i, x, x + 1.0 / (i + 1))
    overhead = 2 * (time.perf_counter() - t0) / b
    share = clocks["cpu"] / clocks["wall"] if clocks["wall"] > 0 and engine.device.type == "cpu" else 1.0
    return Costs(mst, traj, vis, overhead, b, cpu_share=share, threads=torch.get_num_threads())


def expected_evals(config: DiskConfig) -> float:
    """A prior guess of the evaluations per branch and rollout step (for the time estimate only)."""
    k = config.diffusion_steps
    if config.policy == "none":
        return float(k)
    if config.policy == "uniform":
        return float(config.uniform_count)
    w = min(k, config.warmup)
    # warm-up, then at best one compute per C_max + 1 steps; the test and the gate add some
    return min(float(k), 1.25 * (w + (k - w) / (config.max_skips + 1)))


@dataclass
class Plan:
    runs: list  # (label, n samples, steps, evals_t, evals_v)

    def seconds(self, costs: Costs) -> float:
        return sum(s * costs.step(n, et, ev) for _, n, s, et, ev in self.runs)


def build_plan(cfg: EvalConfig, specs: Sequence[Spec]) -> Plan:
    k = cfg.diffusion_steps
    n_win = cfg.scenes * cfg.windows
    none, disk = DiskConfig(policy="none", diffusion_steps=k), DiskConfig(diffusion_steps=k)
    runs = [
        ("open loop: none", n_win, 1, k, k),
        ("open loop: disk", n_win, 1, expected_evals(disk), expected_evals(disk)),
        ("closed loop: none", cfg.scenes, cfg.steps, k, k),
        ("closed loop: disk", cfg.scenes, cfg.steps, expected_evals(disk), expected_evals(disk)),
    ]
    for sp in specs:
        e = expected_evals(sp.config)
        runs.append((sp.label, cfg.scenes, cfg.pareto_steps, e, e))
    return Plan(runs)


# -- running ------------------------------------------------------------------------------------
@dataclass
class Run:
    """One configuration rolled out on a set of samples: per sample and rollout step."""

    frames: np.ndarray  # uint8 [B, S, H, W, 3]
    trajectories: np.ndarray  # [B, S, T, 3] each step's prediction relative to its frame
    evals: dict  # branch -> [B, S]
    records: list  # per step: {branch: BranchRecord}
    timings: dict  # component -> [S] seconds per engine batch (summed over batches)
    seconds: float

    @property
    def paths(self) -> np.ndarray:  # [B, S, 3] driven poses relative to the start frame
        return np.stack([integrate_deltas(m) for m in self.trajectories[:, :, 0].astype(np.float64)])


class Runner:
    def __init__(self, cfg: EvalConfig, engine: RolloutEngine, model, costs: Optional[Costs], bar) -> None:
        self.cfg, self.engine, self.model, self.costs, self.bar = cfg, engine, model, costs, bar

    def tick(self, n: int, config: DiskConfig) -> None:
        if self.bar is not None and self.costs is not None:
            e = expected_evals(config)
            inc = self.costs.step(n, e, e)
            if self.bar.n + inc > self.bar.total:  # the estimate was short: grow the bar, never overfill it
                self.bar.total = self.bar.n + inc
            self.bar.update(inc)

    def rollout(self, frames: np.ndarray, poses: np.ndarray, seeds: Sequence[int], config: DiskConfig, steps: int, label: str) -> Run:
        """``steps`` closed-loop rollout steps of every sample (engine batches of ``cfg.batch``)."""
        if self.bar is not None:
            self.bar.set_postfix_str(label[:48])
        b_all = len(seeds)
        out_f, out_t, recs = [], [], [dict() for _ in range(steps)]
        evals = {b: [] for b in BRANCHES}
        timings: dict = {}
        t0 = time.perf_counter()
        chunks = [range(i, min(b_all, i + self.cfg.batch)) for i in range(0, b_all, self.cfg.batch)]
        per_chunk_records = []
        for ch in chunks:
            idx = list(ch)
            state = self.engine.start(torch.from_numpy(frames[idx]), torch.from_numpy(poses[idx]), [seeds[i] for i in idx])
            res = []
            for _ in range(steps):
                res.append(self.engine.step(state, config))
                self.tick(len(idx), config)
            out_f.append(np.stack([r.frames.numpy() for r in res], axis=1))
            out_t.append(np.stack([r.trajectory.numpy() for r in res], axis=1))
            for b in BRANCHES:
                evals[b].append(np.stack([r.evaluations(b).numpy() for r in res], axis=1))
            for key in res[0].timings:
                v = np.array([r.timings[key] for r in res])
                timings[key] = timings.get(key, 0) + v
            per_chunk_records.append([r.records for r in res])
        for s in range(steps):
            for b in BRANCHES:
                recs[s][b] = _cat_records([pc[s][b] for pc in per_chunk_records])
        return Run(
            frames=np.concatenate(out_f), trajectories=np.concatenate(out_t),
            evals={b: np.concatenate(v) for b, v in evals.items()}, records=recs,
            timings={k: v.tolist() for k, v in timings.items()}, seconds=time.perf_counter() - t0,
        )


def _cat_records(recs):
    from ..orchestration.controller import BranchRecord

    if len(recs) == 1:
        return recs[0]
    cat = lambda name: torch.cat([getattr(r, name) for r in recs], dim=1)  # noqa: E731
    return BranchRecord(
        decisions=cat("decisions"), safety=cat("safety"), diffs=cat("diffs"), forced=cat("forced"),
        parts={p: torch.cat([r.parts[p] for r in recs], dim=1) for p in recs[0].parts},
        smooth=cat("smooth"),
    )


# -- metrics per unit ---------------------------------------------------------------------------
def frame_mse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-unit MSE (uint8 scale) over every axis but the first."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return (d * d).reshape(len(d), -1).mean(1)


def seam_ratio(frames: np.ndarray, patch: int) -> np.ndarray:
    """Per unit: the mean absolute step between neighbouring pixels across the codec's patch
    boundaries (every ``patch`` rows and columns) over the same between all other neighbours.
    About 1 for natural frames; above 1 where the patch grid shows."""
    f = np.asarray(frames, np.float64)
    f = f.reshape(-1, *f.shape[-3:]) if f.ndim > 4 else f
    n = len(frames)
    dx = np.abs(np.diff(f, axis=2)).mean(-1)  # [m, H, W-1]: between columns j and j+1
    dy = np.abs(np.diff(f, axis=1)).mean(-1)  # [m, H-1, W]
    bx = (np.arange(dx.shape[2]) + 1) % patch == 0
    by = (np.arange(dy.shape[1]) + 1) % patch == 0
    m = len(f)
    across = np.concatenate((dx[:, :, bx].reshape(m, -1), dy[:, by, :].reshape(m, -1)), 1).mean(1)
    within = np.concatenate((dx[:, :, ~bx].reshape(m, -1), dy[:, ~by, :].reshape(m, -1)), 1).mean(1)
    r = across / np.maximum(within, 1e-9)
    return r.reshape(n, -1).mean(1)


def constant_velocity(last: np.ndarray, horizon: int) -> np.ndarray:
    """``[n, 3]`` last frame-to-frame motions -> ``[n, horizon, 3]`` poses relative to the current
    frame, the motion repeated (composed in SE(2))."""
    out = np.empty((len(last), horizon, 3), dtype=np.float64)
    p = np.asarray(last, np.float64)
    out[:, 0] = p
    for j in range(1, horizon):
        out[:, j] = compose(out[:, j - 1], last.astype(np.float64))
    return out


def _scores(scenes, start, paths) -> dict:
    from ..world.scoring import score_path

    rows = [score_path(sc, start, paths[b]) for b, sc in enumerate(scenes)]
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def decision_counts(records: Sequence[dict], branch: str) -> dict:
    """Which rule made the decisions of ``branch`` (summed over samples and rollout steps):
    skips (each one the second-order test's), and how each run of skips ended: the cap, the test,
    the gate, a stall, or the end of the K steps; and, where the cap ended a run, how often the test
    would have allowed one more skip."""
    c = dict(skips=0, runs=0, ended_by_cap=0, ended_by_test=0, ended_by_gate=0, ended_by_stall=0,
             open_at_end=0, cap_while_test_passes=0, test_consulted=0, test_passed=0)
    for rec in records:
        r = rec[branch]
        d = r.decisions.numpy()
        safety, forced = r.safety.numpy(), r.forced.numpy()
        cap, stall = r.parts["cap"].numpy(), r.parts["stall"].numpy()
        smooth = r.smooth.numpy()
        skip = ~d
        c["skips"] += int(skip.sum())
        starts = skip[1:] & d[:-1]
        c["runs"] += int(starts.sum()) + int(skip[0].sum())
        end = d[1:] & skip[:-1]  # compute at i (>= 1) right after a skip
        capped = end & cap[1:]
        c["ended_by_cap"] += int(capped.sum())
        c["cap_while_test_passes"] += int((capped & smooth[:-1]).sum())
        c["ended_by_stall"] += int((end & stall[1:] & ~cap[1:]).sum())
        c["ended_by_gate"] += int((end & forced[1:]).sum())
        c["ended_by_test"] += int((end & ~safety[1:] & ~forced[1:]).sum())
        c["open_at_end"] += int(skip[-1].sum())
        own = ~safety & ~forced  # decisions the pending test made
        c["test_consulted"] += int(own[3:].sum())  # from step 3 on, the pending decision is the test's
        c["test_passed"] += int((own & skip)[3:].sum())
    return c


def forced_by(records: Sequence[dict]) -> dict:
    """Vision computes the gate forced (that vision alone would have skipped), by the part of the
    trajectory's sigma that was set at that step (summed over samples and rollout steps)."""
    out = {"forced": 0, "warmup": 0, "cap": 0, "stall": 0}
    for rec in records:
        forced = rec["vision"].forced
        out["forced"] += int(forced.sum())
        for part in ("warmup", "cap", "stall"):
            out[part] += int((forced & rec["trajectory"].parts[part]).sum())
    return out


# -- the evaluation -------------------------------------------------------------------------------
def evaluate(cfg: EvalConfig, progress: Optional[bool] = None, estimate_only: bool = False) -> dict:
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
        "model": cfg.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "settings": {k_: (list(v) if isinstance(v, tuple) else v) for k_, v in asdict(cfg).items()},
        "machine": machine(),
        "costs": asdict(costs),
        "estimate_s": est,
        "plan": [{"label": r[0], "samples": r[1], "steps": r[2], "estimate_s": r[2] * costs.step(r[1], r[3], r[4])} for r in plan.runs],
    }
    report["estimate_idle_s"] = est * costs.idle_factor
    print(f"disk eval: {len(plan.runs)} runs, estimated {est / 60:.1f} min at the machine's load now "
          f"(this process got {100 * costs.cpu_share:.0f}% of a core while timing; on an idle machine about "
          f"{report['estimate_idle_s'] / 60:.1f} min) "
          f"(measured: VisDiT {1000 * costs.vision_s:.1f} ms, TrajDiT {1000 * costs.trajectory_s:.2f} ms, "
          f"MST {1000 * costs.mst_s:.1f} ms per sample and call)", file=sys.stderr, flush=True)
    if estimate_only:
        return report
    if progress is None:
        progress = sys.stderr.isatty()
    from tqdm import tqdm

    bar = tqdm(total=round(est, 1), unit="s", desc="disk eval (estimated seconds)", file=sys.stderr,
               disable=not progress, dynamic_ncols=True, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} est. s [{elapsed}<{remaining}{postfix}]")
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


def open_loop(cfg: EvalConfig, run: Runner, model, scenes) -> dict:
    """Teacher-forced windows: one rollout step from the true context at ``windows`` frames of every
    scene; next-frame PSNR against copy-last, trajectory L2 against constant velocity."""
    t, h = model.context_frames, model.traj_len
    last = scenes[0].num_frames - h - 2
    idx = [int(v) for v in np.linspace(t - 1, min(last, t - 1 + 40 * cfg.windows), cfg.windows)]
    win = [(sc, i) for sc in scenes for i in idx]
    frames, poses = stacked_context([sc for sc, _ in win], [i for _, i in win], t)
    truth_next = np.stack([sc.frames(i + 1, 1)[0] for sc, i in win])
    truth_traj = np.stack([sc.future_poses(i, horizon=h) for sc, i in win]).astype(np.float64)
    seeds = [sc.seed * 16 + w for sc in scenes for w in range(len(idx))]  # one noise per window (windows <= 16)
    k = cfg.diffusion_steps
    out = {"windows": len(win), "indices": idx, "units": {}}
    units = out["units"]
    units["copy-last"] = {"mse": frame_mse(frames[:, -1], truth_next)}
    cv = constant_velocity(poses[:, -1], h)
    units["constant velocity"] = {f"l2_{s}": v for s, v in l2_at_horizons(cv, truth_traj).items()}
    for label, c in (("none", DiskConfig(policy="none", diffusion_steps=k)), ("disk", DiskConfig(diffusion_steps=k))):
        r = run.rollout(frames, poses, seeds, c, 1, f"open loop: {label}")
        u = {"mse": frame_mse(r.frames[:, 0], truth_next)}
        u.update({f"l2_{s}": v for s, v in l2_at_horizons(r.trajectories[:, 0], truth_traj).items()})
        u["evals_trajectory"], u["evals_vision"] = r.evals["trajectory"][:, 0], r.evals["vision"][:, 0]
        units[label] = u
    rs = cfg.resamples
    n, cl, cvu = units["none"], units["copy-last"], units["constant velocity"]
    targets = {}
    gain = stats.psnr_diff_ci(n["mse"], cl["mse"], resamples=rs)
    targets["next-frame PSNR"] = {
        "value": stats.psnr_ci(n["mse"], resamples=rs).as_dict(),
        "baseline": stats.psnr_ci(cl["mse"], resamples=rs).as_dict(),
        "baseline_name": "copy last frame",
        "diff": gain.as_dict(),
        "target": f"model - copy-last >= {TARGET_PSNR_GAIN_DB} dB",
        "met": gain.value >= TARGET_PSNR_GAIN_DB,
        "met_with_ci": gain.lo >= TARGET_PSNR_GAIN_DB,
    }
    for hz in ("1s", "2s", "3s"):
        key = f"l2_{hz}"
        if key not in n:
            continue
        ratio = stats.ratio_ci(n[key], cvu[key], resamples=rs)
        limit = TARGET_L2_1S_RATIO if hz == "1s" else 1.0
        targets[f"trajectory L2 at {hz}"] = {
            "value": stats.mean_ci(n[key], resamples=rs).as_dict(),
            "baseline": stats.mean_ci(cvu[key], resamples=rs).as_dict(),
            "baseline_name": "constant velocity",
            "diff": stats.paired_diff_ci(n[key], cvu[key], resamples=rs).as_dict(),
            "ratio": ratio.as_dict(),
            "target": f"model / constant velocity {'<=' if hz == '1s' else '<'} {limit:g}",
            "met": ratio.value <= limit if hz == "1s" else ratio.value < limit,
            "met_with_ci": ratio.hi <= limit if hz == "1s" else ratio.hi < limit,
        }
    out["targets"] = targets
    out["disk_vs_none"] = {
        "frame_psnr_diff_db": stats.psnr_diff_ci(units["disk"]["mse"], n["mse"], resamples=rs).as_dict(),
        **{f"{key}_diff_m": stats.paired_diff_ci(units["disk"][key], n[key], resamples=rs).as_dict() for key in n if key.startswith("l2_")},
        "evals": {b: float(units["disk"][f"evals_{b}"].mean()) for b in BRANCHES},
    }
    out["summary"] = {
        label: {key: (stats.psnr_ci(v, resamples=rs) if key == "mse" else stats.mean_ci(v, resamples=rs)).as_dict()
                for key, v in u.items() if not key.startswith("evals")}
        for label, u in units.items()
    }
    out["units"] = {label: {key: np.asarray(v).tolist() for key, v in u.items()} for label, u in units.items()}
    return out


def closed_loop(cfg: EvalConfig, run: Runner, model, scenes):
    """``steps`` closed-loop rollout steps under none (the targets; also the Pareto reference) and
    under DISK's defaults, from frame ``context_frames - 1`` of every scene."""
    t = model.context_frames
    start = t - 1
    frames, poses = stacked_context(scenes, start, t)
    seeds = [sc.seed for sc in scenes]
    k, rs = cfg.diffusion_steps, cfg.resamples
    truth_frames = np.stack([sc.frames(start + 1, cfg.steps) for sc in scenes])
    truth_paths = np.stack([sc.future_poses(start, horizon=cfg.steps) for sc in scenes]).astype(np.float64)
    ref = run.rollout(frames, poses, seeds, DiskConfig(policy="none", diffusion_steps=k), cfg.steps, "closed loop: none")
    disk = run.rollout(frames, poses, seeds, DiskConfig(diffusion_steps=k), cfg.steps, "closed loop: disk")
    cv_paths = integrate_deltas(np.repeat(poses[:, -1:].astype(np.float64), cfg.steps, axis=1))
    patch = model.codec.image_size[0] // model.codec.grid[0]
    out: dict = {"steps": cfg.steps, "start": start, "patch": patch}
    scores = {"none": _scores(scenes, start, ref.paths), "disk": _scores(scenes, start, disk.paths),
              "constant velocity": _scores(scenes, start, cv_paths)}
    targets = {}
    for name, limit in TARGET_SCORES.items():
        v = stats.mean_ci(scores["none"][name], resamples=rs)
        targets[name] = {
            "value": v.as_dict(), "baseline": stats.mean_ci(scores["constant velocity"][name], resamples=rs).as_dict(),
            "baseline_name": "constant velocity driver", "target": f">= {limit}",
            "met": v.value >= limit, "met_with_ci": v.lo >= limit,
        }
    seams = seam_ratio(ref.frames, patch)
    seams_true = seam_ratio(truth_frames, patch)
    sr = stats.ratio_ci(seams, seams_true, resamples=rs)
    targets["patch seams"] = {
        "value": stats.mean_ci(seams, resamples=rs).as_dict(), "baseline": stats.mean_ci(seams_true, resamples=rs).as_dict(),
        "baseline_name": "the world's frames", "ratio": sr.as_dict(),
        "target": f"seam ratio / the world's <= {SEAM_MARGIN:g}",
        "met": sr.value <= SEAM_MARGIN, "met_with_ci": sr.hi <= SEAM_MARGIN,
    }
    out["targets"] = targets
    rows = {}
    for label, r in (("none", ref), ("disk", disk)):
        l2 = np.linalg.norm(r.paths[..., :2] - truth_paths[..., :2], axis=-1)  # [B, S]
        row = {
            "evals": {b: stats.mean_ci(r.evals[b].mean(1), resamples=rs).as_dict() for b in BRANCHES},
            "ms_per_step_all_scenes": {c.removesuffix("_s"): 1000 * float(np.median(v)) for c, v in r.timings.items()},
            "path_l2_m": stats.mean_ci(l2.mean(1), resamples=rs).as_dict(),
            "frame_psnr_db": stats.psnr_ci(frame_mse(r.frames, truth_frames), resamples=rs).as_dict(),
            "scores": {key: stats.mean_ci(v, resamples=rs).as_dict() for key, v in scores[label].items()},
        }
        rows[label] = row
    rows["constant velocity"] = {
        "path_l2_m": stats.mean_ci(np.linalg.norm(cv_paths[..., :2] - truth_paths[..., :2], axis=-1).mean(1), resamples=rs).as_dict(),
        "scores": {key: stats.mean_ci(v, resamples=rs).as_dict() for key, v in scores["constant velocity"].items()},
    }
    dev = deviation(disk, ref, cfg.steps)
    rows["disk"]["deviation"] = summarize_deviation(dev, rs)
    out["rows"] = rows
    return out, ref


def deviation(run: Run, ref: Run, steps: int) -> dict:
    """Per scene and rollout step: the frame MSE and the mean (x, y) L2 of the predicted trajectory
    against full compute under the same noise."""
    f = run.frames[:, :steps].astype(np.float64) - ref.frames[:, :steps].astype(np.float64)
    mse = (f * f).reshape(*f.shape[:2], -1).mean(-1)  # [B, S]
    l2 = np.linalg.norm(run.trajectories[:, :steps, :, :2] - ref.trajectories[:, :steps, :, :2], axis=-1).mean(-1)
    return {"mse": mse, "traj_l2": l2}


def summarize_deviation(dev: dict, rs: int) -> dict:
    mse, l2 = dev["mse"], dev["traj_l2"]
    return {
        "psnr_db": stats.psnr_ci(mse.mean(1), resamples=rs).as_dict(),
        "traj_l2_m": stats.mean_ci(l2.mean(1), resamples=rs).as_dict(),
        "psnr_db_per_step": [stats.psnr_of_mse(mse[:, s]) for s in range(mse.shape[1])],
        "traj_l2_m_per_step": l2.mean(0).tolist(),
    }


def pareto(cfg: EvalConfig, run: Runner, model, scenes, specs: Sequence[Spec], ref: Run) -> dict:
    t = model.context_frames
    frames, poses = stacked_context(scenes, t - 1, t)
    seeds = [sc.seed for sc in scenes]
    p, rs = cfg.pareto_steps, cfg.resamples
    rows = {}
    units = {}
    done: dict = {}
    for sp in specs:
        key = sp.config.model_dump_json()
        if key in done:  # the same configuration under two labels (e.g. the paper's gate point)
            r = done[key]
        else:
            r = run.rollout(frames, poses, seeds, sp.config, p, sp.label)
            done[key] = r
        dev = deviation(r, ref, p)
        row = {
            "family": sp.family,
            "config": sp.config.trace_config(),
            "evals": {b: stats.mean_ci(r.evals[b].mean(1), resamples=rs).as_dict() for b in BRANCHES},
            "evals_first_step": {b: float(r.evals[b][:, 0].mean()) for b in BRANCHES},
            **summarize_deviation(dev, rs),
            "first_step_psnr_db": stats.psnr_of_mse(dev["mse"][:, 0]),
        }
        if sp.config.policy == "disk":
            row["decisions"] = {b: decision_counts(r.records, b) for b in BRANCHES}
            row["forced_by"] = forced_by(r.records)
        rows[sp.label] = row
        units[sp.label] = {"mse": dev["mse"].mean(1), "traj_l2": dev["traj_l2"].mean(1),
                           "evals_vision": r.evals["vision"].mean(1), "evals_trajectory": r.evals["trajectory"].mean(1),
                           "mse_first": dev["mse"][:, 0]}
    labels = [lab for lab in rows if rows[lab]["family"] != "ablation"]
    front_v = stats.pareto_front([rows[lab]["evals"]["vision"]["value"] for lab in labels],
                                 [rows[lab]["psnr_db"]["value"] for lab in labels])
    front_t = stats.pareto_front([rows[lab]["evals"]["trajectory"]["value"] for lab in labels],
                                 [rows[lab]["traj_l2_m"]["value"] for lab in labels], higher_is_better=False)
    for lab, fv, ft in zip(labels, front_v, front_t):
        rows[lab]["front_vision"], rows[lab]["front_trajectory"] = fv, ft
    return {"steps": p, "rows": rows, "units": {lab: {key: v.tolist() for key, v in u.items()} for lab, u in units.items()}}


def gate_analysis(cfg: EvalConfig, par: dict) -> dict:
    """The gate variants against the paper's gate (paired over scenes, same noise), the equal-cost
    comparison against gate none's theta sweep, and which rule ends the skip runs."""
    d = DiskConfig()
    rows, units, rs = par["rows"], par["units"], cfg.resamples
    out: dict = {"reuse": {}}
    for reuse in ("hold", "linear"):
        paper = disk_label(d.theta, d.max_skips, reuse)
        if paper not in rows:
            continue
        pu = {key: np.asarray(v) for key, v in units[paper].items()}
        cmp = {}
        for gate in GATE_VARIANTS:
            lab = gate_label(gate, d.theta, d.max_skips, reuse)
            u = {key: np.asarray(v) for key, v in units[lab].items()}
            cmp[gate] = {
                "label": lab,
                "psnr_diff_db": stats.psnr_diff_ci(u["mse"], pu["mse"], resamples=rs).as_dict(),
                "first_step_psnr_diff_db": stats.psnr_diff_ci(u["mse_first"], pu["mse_first"], resamples=rs).as_dict(),
                "vision_evals_diff": stats.paired_diff_ci(u["evals_vision"], pu["evals_vision"], resamples=rs).as_dict(),
                "traj_l2_diff_m": stats.paired_diff_ci(u["traj_l2"], pu["traj_l2"], resamples=rs).as_dict(),
            }
        out["reuse"][reuse] = {"paper": paper, "variants": cmp, "decisions": rows[paper]["decisions"],
                               "forced_by": rows[paper]["forced_by"]}
    # equal cost: gate none's (theta) curve at the paper gate's VisDiT evaluations (hold)
    curve = []
    for th in cfg.thetas:
        lab = gate_label("none", th, d.max_skips, "hold")
        if lab in rows:
            curve.append((rows[lab]["evals"]["vision"]["value"], rows[lab]["psnr_db"]["value"], lab))
    paper = disk_label(d.theta, d.max_skips, "hold")
    if len(curve) >= 2 and paper in rows:
        curve.sort()
        x = rows[paper]["evals"]["vision"]["value"]
        xs, ys = [c[0] for c in curve], [c[1] for c in curve]
        inside = xs[0] <= x <= xs[-1]
        near = min(curve, key=lambda c: abs(c[0] - x))[2]
        out["equal_cost"] = {
            "paper_evals_vision": x,
            "paper_psnr_db": rows[paper]["psnr_db"]["value"],
            "none_curve": [{"label": c[2], "evals_vision": c[0], "psnr_db": c[1]} for c in curve],
            "none_psnr_at_paper_cost_db": float(np.interp(x, xs, ys)) if inside else None,
            # the nearest-cost point of gate none's sweep, paired against the paper's gate
            "nearest": near,
            "nearest_psnr_diff_db": stats.psnr_diff_ci(units[paper]["mse"], units[near]["mse"], resamples=rs).as_dict(),
            "nearest_evals_diff": stats.paired_diff_ci(units[paper]["evals_vision"], units[near]["evals_vision"], resamples=rs).as_dict(),
        }
    return out


# -- reporting ---------------------------------------------------------------------------------
def figure(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["pareto"]["rows"]
    colours = {"uniform": "#1f77b4", "disk": "#d62728", "ancestor": "#2ca02c", "gate": "#9467bd", "ablation": "#7f7f7f"}
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2), dpi=110)
    for ax, branch, key, front, ylabel in (
        (axes[0], "vision", "psnr_db", "front_vision", "frame PSNR against full compute [dB] (higher is closer)"),
        (axes[1], "trajectory", "traj_l2_m", "front_trajectory", "trajectory L2 against full compute [m] (lower is closer)"),
    ):
        for lab, r in rows.items():
            if r["family"] == "ablation":
                continue
            x, y = r["evals"][branch]["value"], r[key]["value"]
            linear = r["config"]["reuse"] == "linear"
            ax.errorbar([x], [y], yerr=[[max(0, y - r[key]["lo"])], [max(0, r[key]["hi"] - y)]],
                        fmt="s" if linear else "o", mfc="none" if linear else colours[r["family"]],
                        color=colours[r["family"]], ms=5, lw=0.8, capsize=2)
            if r.get(front):
                ax.annotate(lab.replace("disk ", "").replace(", ", "\n"), (x, y), fontsize=5, xytext=(3, 3), textcoords="offset points")
        pts = sorted((r["evals"][branch]["value"], r[key]["value"]) for r in rows.values() if r.get(front))
        if pts:
            ax.plot(*zip(*pts), "k--", lw=0.8, alpha=0.6)
        ax.set_xlabel(f"{'VisDiT' if branch == 'vision' else 'TrajDiT'} evaluations per rollout step (K = {report['settings']['diffusion_steps']})")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    for fam, c in colours.items():
        axes[0].plot([], [], "o", color=c, label=fam)
    axes[0].plot([], [], "s", mfc="none", color="k", label="reuse linear (open)")
    axes[0].legend(fontsize=7)
    ax = axes[2]
    d = DiskConfig()
    picks = [disk_label(d.theta, d.max_skips, "hold"), gate_label("none", d.theta, d.max_skips, "hold"),
             disk_label(d.theta, d.max_skips, "linear"), gate_label("none", d.theta, d.max_skips, "linear")]
    picks += [lab for lab in rows if rows[lab]["family"] == "uniform" and lab.endswith("hold")][:2]
    for lab in picks:
        if lab in rows:
            y = rows[lab]["psnr_db_per_step"]
            ax.plot(range(len(y)), y, "-o", ms=3, label=lab.replace("disk ", ""))
    ax.set_xlabel("rollout step")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("frame PSNR against full compute [dB]", fontsize=8)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    fig.suptitle(f"Deviation from full compute, same noise: {len(report['scenes'])} validation scenes x "
                 f"{report['pareto']['steps']} closed-loop rollout steps (bars: 95% bootstrap CI); dashed: the front", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def result_command(command: str) -> str:
    """The command without the flags that only say where the outputs go."""
    words, out, skip = command.split(), [], False
    for w in words:
        if skip:
            skip = False
            continue
        if w.split("=")[0] in ("--json", "--out", "--figure", "--render"):
            skip = "=" not in w
            continue
        out.append(w)
    return " ".join(out)


def _e(d: dict, nd: int = 2) -> str:
    return stats.Estimate(d["value"], d["lo"], d["hi"]).fmt(nd)


def _num(x: float, nd: int = 2) -> str:
    return "inf" if x == math.inf else f"{x:.{nd}f}"


def _yes(b: bool) -> str:
    return "**yes**" if b else "**no**"


def render(report: dict, cfg: EvalConfig) -> str:
    k = cfg.diffusion_steps
    weights = "random weights" if report["random_weights"] else report["weights"]
    m = report["machine"]
    ol, cl, par, gate = report["open_loop"], report["closed_loop"], report["pareto"], report["gate"]
    n_sc = len(report["scenes"])
    lines = [
        f"<!-- bench:{SECTION}:start -->",
        "## Evaluation on held-out scenes (`make eval`)",
        "",
        f"- command: `{result_command(cfg.command)}`; model {report['model']} ({weights}); K = {k}; validation scenes "
        f"{report['scenes'][0]} .. {report['scenes'][-1]} ({n_sc}); open loop {ol['windows']} windows; every policy with the same noise",
        f"- machine: {m['cpus']}-core CPU ({m['processor']}), {m['torch_threads']} torch thread(s), torch {m['torch']}, "
        f"device {cfg.device}; running time {report['seconds'] / 60:.1f} min (estimated beforehand: {report['estimate_s'] / 60:.1f} min "
        f"at the load then, {report.get('estimate_idle_s', report['estimate_s']) / 60:.1f} min on an idle machine)",
        "- every figure: value [95% percentile bootstrap CI over scenes or windows, "
        f"{cfg.resamples} resamples]; differences between policies are paired (same scenes, same noise)",
        *([f"- a reduced run: {n_sc} scenes and {ol['windows']} open-loop windows, fewer than the full evaluation's 16 and 64 "
           "(`make eval`): its intervals are wider, and what they do not separate is not resolved here", ""]
          if n_sc < 16 or ol["windows"] < 64 else [""]),
        "### Targets (issue 10, item 2), each with its baseline",
        "",
        "| target | model | baseline | model - baseline (paired) | model / baseline | target | met | met at the CI's edge |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, t in list(ol["targets"].items()) + list(cl["targets"].items()):
        nd = 3 if name in TARGET_SCORES or name == "patch seams" else 2
        diff = _e(t["diff"], nd) if "diff" in t else "-"
        ratio = _e(t["ratio"], 2) if "ratio" in t else "-"
        lines.append(f"| {name} | {_e(t['value'], nd)} | {_e(t['baseline'], nd)} ({t['baseline_name']}) | {diff} | {ratio} | "
                     f"{t['target']} | {_yes(t['met'])} | {_yes(t['met_with_ci'])} |")
    met = sum(t["met"] for t in list(ol["targets"].values()) + list(cl["targets"].values()))
    total = len(ol["targets"]) + len(cl["targets"])
    lines += [
        "",
        f"{met} of {total} targets met (point estimates). Open loop: one rollout step, policy `none`, from the true "
        f"context at frames {ol['indices']} of each scene; PSNR in dB, L2 in m. Closed loop: {cl['steps']} rollout steps "
        f"under `none`; the PDMS-like terms are means over scenes (no-collision and comfort are 0/1 per scene); the seam ratio "
        f"is the mean pixel step across the codec's {cl['patch']} x {cl['patch']} patch boundaries over the step elsewhere "
        "(about 1 where no grid shows).",
        "",
        f"### Closed loop, {cl['steps']} rollout steps",
        "",
        "| policy | TrajDiT evals | VisDiT evals | path L2 [m] | frame PSNR vs world [dB] | PDMS-like | NC | DAC | EP | comfort |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in cl["rows"].items():
        sc = r["scores"]
        ev = r.get("evals")
        lines.append(
            f"| {label} | {_e(ev['trajectory'], 1) if ev else '-'} | {_e(ev['vision'], 1) if ev else '-'} | {_e(r['path_l2_m'])} | "
            f"{_e(r['frame_psnr_db']) if 'frame_psnr_db' in r else '-'} | {_e(sc['pdms'])} | {_e(sc['no_collision'])} | "
            f"{_e(sc['drivable_area'])} | {_e(sc['progress'])} | {_e(sc['comfort'])} |"
        )
    dd = cl["rows"]["disk"]["deviation"]
    lines += [
        "",
        f"DISK (defaults) against full compute over the {cl['steps']} steps, same noise: frame PSNR {_e(dd['psnr_db'])} dB, "
        f"trajectory L2 {_e(dd['traj_l2_m'], 3)} m; open loop, one step: frame PSNR difference to `none` "
        f"{_e(ol['disk_vs_none']['frame_psnr_diff_db'])} dB.",
        "",
        f"### Pareto comparison: deviation from full compute ({n_sc} scenes x {par['steps']} closed-loop rollout steps, same noise)",
        "",
        "Frame PSNR and trajectory L2 (mean over the 15 poses) of every rollout step against `none`'s under the same noise, "
        "pooled over steps; evaluations per branch and rollout step. *front*: on the computed Pareto front of its branch "
        "(fewest evaluations for its fidelity) among all rows but the ablations.",
        "",
        "| setting | VisDiT evals | frame PSNR [dB] | front (vision) | TrajDiT evals | trajectory L2 [m] | front (trajectory) | PSNR, first step [dB] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in par["rows"].items():
        lines.append(
            f"| {label} | {_e(r['evals']['vision'], 1)} | {_e(r['psnr_db'])} | {'front' if r.get('front_vision') else ''} | "
            f"{_e(r['evals']['trajectory'], 1)} | {_e(r['traj_l2_m'], 3)} | {'front' if r.get('front_trajectory') else ''} | "
            f"{_num(r['first_step_psnr_db'])} |"
        )
    fv = [lab for lab, r in par["rows"].items() if r.get("front_vision")]
    ft = [lab for lab, r in par["rows"].items() if r.get("front_trajectory")]
    lines += ["", f"On the vision front: {', '.join(fv) or 'none'}.", "", f"On the trajectory front: {', '.join(ft) or 'none'}."]
    lines += front_statements(par)
    if cfg.figure:
        lines += ["", f"![Pareto comparison]({cfg.figure})"]
    lines += gate_section(report, cfg)
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def front_statements(par: dict) -> list[str]:
    """Plain comparisons at (nearly) equal cost: each DISK setting against the uniform setting of
    the same reuse whose VisDiT cost is closest."""
    rows = par["rows"]
    out = []
    for reuse in ("hold", "linear"):
        uni = [(r["evals"]["vision"]["value"], lab) for lab, r in rows.items() if r["family"] == "uniform" and r["config"]["reuse"] == reuse]
        dsk = [(r["evals"]["vision"]["value"], lab) for lab, r in rows.items() if r["family"] == "disk" and r["config"]["reuse"] == reuse]
        if not uni or not dsk:
            continue
        better = sum(1 for x, lab in dsk if any(rows[u]["evals"]["vision"]["value"] <= x and rows[u]["psnr_db"]["value"] >= rows[lab]["psnr_db"]["value"] for _, u in uni))
        out.append(f"- reuse {reuse}: {better} of {len(dsk)} DISK settings are matched or beaten in frame PSNR by a `uniform` "
                   f"setting that costs no more VisDiT evaluations"
                   + (" (against the paper, which finds fixed-step schedules degrade fidelity)." if better else "."))
        d = DiskConfig()
        lab = disk_label(d.theta, d.max_skips, reuse)
        if lab in rows:
            x = rows[lab]["evals"]["vision"]["value"]
            near = min(uni, key=lambda t: abs(t[0] - x))[1]
            du, uu = par["units"][lab], par["units"][near]
            dp = stats.psnr_diff_ci(du["mse"], uu["mse"])
            de = stats.paired_diff_ci(du["evals_vision"], uu["evals_vision"])
            out.append(f"  DISK's defaults ({lab}) against the nearest-cost `{near}`: frame PSNR {dp.fmt(2)} dB "
                       f"({'closer to full compute' if dp.value > 0 else 'further from full compute'}"
                       f"{'' if dp.excludes(0) else ', not significant'}) at {de.fmt(1)} VisDiT evaluations per step"
                       + (" (against the paper)." if dp.value < 0 and dp.excludes(0) else "."))
            anc = f"ancestor (gate none, no seeding), {reuse}"
            if anc in rows:
                au = par["units"][anc]
                ap = stats.psnr_diff_ci(du["mse"], au["mse"])
                ae = stats.paired_diff_ci(du["evals_vision"], au["evals_vision"])
                worse = ap.hi < 0 and ae.value >= 0
                out.append(f"  DISK's defaults against the single-branch ancestor (gate none, no seeding), {reuse}: frame PSNR "
                           f"{ap.fmt(2)} dB at {ae.fmt(1)} VisDiT evaluations per step"
                           + (": the ancestor is closer to full compute for no more cost (against the paper)." if worse else "."))
    return ["", *out] if out else []


def gate_section(report: dict, cfg: EvalConfig) -> list[str]:
    gate = report["gate"]
    d = DiskConfig()
    lines = [
        "",
        f"### The gate, examined (theta = {d.theta:g}, C_max = {d.max_skips}, seeding on)",
        "",
        "Each gate against the paper's (`trajectory_to_vision`: the trajectory's sigma forces vision compute), paired over "
        "scenes with the same noise. The variants forward only some parts of the trajectory's sigma: "
        "`trajectory_to_vision_warmup_stall` (warm-up and stall flags), `trajectory_to_vision_cap` (the cap only); `none` forwards nothing.",
        "",
        "| reuse | gate | frame PSNR - paper's [dB] | first step only [dB] | VisDiT evals - paper's | trajectory L2 - paper's [m] |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = []
    for reuse, g in gate["reuse"].items():
        for name, c in g["variants"].items():
            lines.append(f"| {reuse} | {name} | {_e(c['psnr_diff_db'])} | {_e(c['first_step_psnr_diff_db'])} | "
                         f"{_e(c['vision_evals_diff'], 1)} | {_e(c['traj_l2_diff_m'], 3)} |")
            verdicts.append(gate_verdict(reuse, name, c))
    lines += ["", *verdicts]
    for reuse, g in gate["reuse"].items():
        f = g.get("forced_by")
        if f is None:
            continue
        lines.append(f"- {reuse}: the paper's gate forced {f['forced']} vision computes that vision would have skipped; the "
                     f"trajectory flag behind them: warm-up {f['warmup']}, C_max cap {f['cap']}, stall {f['stall']} (both branches "
                     "share the seeded warm-up W_s, so a forwarded warm-up flag never forces anything).")
    eq = gate.get("equal_cost")
    if eq:
        if eq["none_psnr_at_paper_cost_db"] is not None:
            diff = eq["paper_psnr_db"] - eq["none_psnr_at_paper_cost_db"]
            lines += ["", f"- Equal cost (hold): the paper's gate reaches {eq['paper_psnr_db']:.2f} dB at {eq['paper_evals_vision']:.1f} VisDiT "
                      f"evaluations; gate `none`, its theta swept, reaches {eq['none_psnr_at_paper_cost_db']:.2f} dB at that cost "
                      f"(interpolated): the gate {'gains' if diff > 0 else 'loses'} {abs(diff):.2f} dB at equal cost"
                      f"{' (against the paper)' if diff <= 0 else ''}."]
        else:
            lines += ["", f"- Equal cost (hold): the paper's gate's cost ({eq['paper_evals_vision']:.1f} VisDiT evaluations) lies outside "
                      "gate `none`'s theta sweep; no interpolation."]
        if "nearest" in eq:
            dp, de = eq["nearest_psnr_diff_db"], eq["nearest_evals_diff"]
            against = dp["hi"] < 0 or (not (dp["lo"] > 0) and de["lo"] > 0)
            lines.append(f"- Nearest cost (hold): the paper's gate against `{eq['nearest']}`, paired: frame PSNR {_e(dp)} dB at "
                         f"{_e(de, 1)} VisDiT evaluations per step: the paper's gate is "
                         + ("closer to full compute" if dp["lo"] > 0 else "further from full compute" if dp["hi"] < 0 else "not distinguishably closer")
                         + (" (against the paper)." if against else "."))
    lines += ["", "#### Which rule ends the skip runs", "",
              "| reuse | branch | skips (all decided by the test) | runs of skips | ended by the cap | ended by the test | by the gate | by a stall | open at step K | test would have skipped again at the cap | test passes when consulted |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for reuse, g in gate["reuse"].items():
        for b, c in g["decisions"].items():
            ended = max(1, c["ended_by_cap"] + c["ended_by_test"] + c["ended_by_gate"] + c["ended_by_stall"])
            lines.append(
                f"| {reuse} | {b} | {c['skips']} | {c['runs']} | {c['ended_by_cap']} ({100 * c['ended_by_cap'] / ended:.0f}%) | "
                f"{c['ended_by_test']} ({100 * c['ended_by_test'] / ended:.0f}%) | {c['ended_by_gate']} | {c['ended_by_stall']} | "
                f"{c['open_at_end']} | {100 * c['cap_while_test_passes'] / max(1, c['ended_by_cap']):.0f}% | "
                f"{100 * c['test_passed'] / max(1, c['test_consulted']):.0f}% |"
            )
            others = {"test": c["ended_by_test"] / ended, "gate": c["ended_by_gate"] / ended, "stall": c["ended_by_stall"] / ended}
            notes.append((reuse, b, c["ended_by_cap"] / ended, c["cap_while_test_passes"] / max(1, c["ended_by_cap"]), others))
    lines += ["", *cap_meaning(notes, d.max_skips)]
    return lines


def gate_verdict(reuse: str, name: str, c: dict) -> str:
    p, e = c["psnr_diff_db"], c["vision_evals_diff"]
    sig = p["lo"] > 0 or p["hi"] < 0
    closer = p["value"] > 0
    cheaper = e["value"] < 0
    if sig and closer and e["value"] <= 0:
        verdict = (f"better than the paper's gate: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] closer to full compute "
                   f"with {-e['value']:.1f} fewer VisDiT evaluations per step (against the paper)")
    elif sig and not closer and e["value"] >= 0:
        verdict = f"worse than the paper's gate: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] at {e['value']:+.1f} VisDiT evaluations per step"
    elif not sig:
        verdict = (f"not distinguishable from the paper's gate in frame PSNR ({p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}]) "
                   f"at {e['value']:+.1f} VisDiT evaluations per step" + (" (cheaper with no measurable loss: against the paper)" if cheaper and e["hi"] < 0 else ""))
    else:
        verdict = (f"a trade: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] for {e['value']:+.1f} VisDiT evaluations per step; "
                   "see the equal-cost line")
    return f"- {reuse}, gate `{name}`: {verdict}."


def cap_meaning(notes, cmax: int) -> list[str]:
    out = []
    for reuse, b, cap_share, passes, others in notes:
        if cap_share >= 0.8 and passes >= 0.8:
            out.append(f"- {reuse}, {b}: the cap ends {100 * cap_share:.0f}% of the skip runs and the test would have skipped on in "
                       f"{100 * passes:.0f}% of them: the second-order test passes almost by construction, so after the warm-up the "
                       f"branch computes about every {cmax + 1}th step; DISK's schedule is then set by C_max (nearly a uniform grid), not by the test.")
        else:
            rest = ", ".join(f"the {k} {100 * v:.0f}%" for k, v in others.items())
            out.append(f"- {reuse}, {b}: the cap ends {100 * cap_share:.0f}% of the skip runs (the test would have skipped on in "
                       f"{100 * passes:.0f}% of those); {rest}.")
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="disk eval", description="policies against full compute on held-out scenes, with confidence intervals")
    d = EvalConfig()
    p.add_argument("--quick", action="store_true", help=f"a small run of the same plan ({', '.join(f'{k}={v}' for k, v in QUICK.items())})")
    p.add_argument("--estimate", action="store_true", help="print the plan's estimated running time and stop")
    p.add_argument("--scenes", type=int, default=None, help=f"validation scenes (default {d.scenes})")
    p.add_argument("--windows", type=int, default=None, help=f"open-loop windows per scene (default {d.windows})")
    p.add_argument("--steps", type=int, default=None, help=f"closed-loop rollout steps under none and disk (default {d.steps})")
    p.add_argument("--pareto-steps", type=int, default=None, help=f"closed-loop rollout steps of each Pareto setting (default {d.pareto_steps})")
    p.add_argument("--diffusion-steps", type=int, default=None, help=f"K (default {d.diffusion_steps})")
    p.add_argument("--ablations", action="store_true", help="also W, eps and gamma / lambda ablations")
    p.add_argument("--batch", type=int, default=d.batch, help="samples per engine batch")
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default torch's)")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--out", default="BENCHMARKS.md", help="benchmarks file to write the section into ('' for none)")
    p.add_argument("--figure", default=d.figure)
    p.add_argument("--render", default=None, metavar="FILE", help="only re-render the section and figure from a report saved with --json")
    a = p.parse_args(argv)
    if a.render:
        import json

        try:
            report = json.loads(Path(a.render).read_text())
            cfg = EvalConfig(**{k_: (tuple(v) if isinstance(v, list) else v) for k_, v in report["settings"].items()})
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"--render: cannot read the report {a.render}: {e}")
        cfg = replace(cfg, out=a.out or None, figure=a.figure or None)
        if cfg.figure:
            figure(report, Path(cfg.figure))
        text = render(report, cfg)
        if cfg.out:
            from ..bench.report import write_section

            write_section(Path(cfg.out), text, SECTION)
        print(text)
        return 0
    base = EvalConfig(**QUICK) if a.quick else EvalConfig()
    over = {n: getattr(a, n) for n in ("scenes", "windows", "steps", "pareto_steps", "diffusion_steps") if getattr(a, n) is not None}
    cfg = replace(base, **over)
    for name, lo, hi in (("scenes", 1, 1000), ("windows", 1, 16), ("steps", 1, 200), ("pareto_steps", 1, 200),
                         ("diffusion_steps", 2, 1000), ("batch", 1, 1024)):
        v = getattr(cfg, name) if name != "batch" else a.batch
        if not lo <= v <= hi:
            p.error(f"--{name.replace('_', '-')} must be in [{lo}, {hi}], got {v}")
    if cfg.pareto_steps > cfg.steps:
        p.error(f"--pareto-steps must be <= --steps ({cfg.steps}): the reference is the first steps of the none run, got {cfg.pareto_steps}")
    if a.threads is not None and not 1 <= a.threads <= 256:
        p.error(f"--threads must be in [1, 256], got {a.threads}")
    if a.checkpoint is not None and not Path(a.checkpoint).is_file():
        p.error(f"--checkpoint: no such file: {a.checkpoint}")
    cfg = replace(cfg, ablations=a.ablations, batch=a.batch, model=a.model, checkpoint=a.checkpoint, device=a.device,
                  threads=a.threads, json=a.json, out=a.out or None, figure=a.figure or None,
                  quick=a.quick, command=" ".join(["disk eval", *argv]))
    t0 = time.perf_counter()
    report = evaluate(cfg, estimate_only=a.estimate)
    if a.estimate:
        for r in report["plan"]:
            print(f"  {r['label']}: {r['samples']} samples x {r['steps']} rollout steps, ~{r['estimate_s']:.0f} s")
        print(f"estimated running time: {report['estimate_s'] / 60:.1f} min ({len(report['plan'])} runs) at "
              f"{report['machine']['torch_threads']} torch thread(s) and the machine's load now; "
              f"about {report['estimate_idle_s'] / 60:.1f} min on an idle machine")
        return 0
    if cfg.figure:
        figure(report, Path(cfg.figure))
    text = render(report, cfg)
    if cfg.json:
        import json

        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json).write_text(json.dumps(report, indent=1, default=_json_default))
    if cfg.out:
        from ..bench.report import write_section

        write_section(Path(cfg.out), text, SECTION)
    print(text)
    print(f"disk eval: done in {(time.perf_counter() - t0) / 60:.1f} min (estimated {report['estimate_s'] / 60:.1f} min)", file=sys.stderr)
    return 0


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


if __name__ == "__main__":
    raise SystemExit(main())
