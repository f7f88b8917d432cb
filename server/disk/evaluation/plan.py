"""What ``disk eval`` runs: its settings (:class:`EvalConfig`), the targets, the Pareto grid and the
cost model that estimates the running time before anything runs."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from disk_client.protocol import DiskConfig

from ..orchestration import RolloutEngine
from ..orchestration.controller import BranchController
from ..world import split_seeds
from . import stats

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
    checkpoint: str | None = None
    device: str = "cpu"
    threads: int | None = None
    seed_offset: int = 0
    resamples: int = stats.RESAMPLES
    json: str | None = None
    out: str | None = "BENCHMARKS.md"
    figure: str | None = "docs/figures/pareto.png"
    command: str = "disk eval"
    quick: bool = False

    @property
    def uniform_ns(self) -> list[int]:
        k = self.diffusion_steps
        return sorted({min(k, max(1, round(f * k))) for f in self.uniform_fractions})


QUICK: dict[str, Any] = dict(
    scenes=2,
    windows=2,
    steps=3,
    pareto_steps=2,
    diffusion_steps=30,
    resamples=500,
    uniform_fractions=(0.2, 0.5),
    thetas=(0.01, 0.03),
    max_skips=(4, 8),
)


def val_seeds(n: int, offset: int = 0) -> list[int]:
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
            specs.append(
                Spec(
                    f"uniform N={n}, {reuse}",
                    "uniform",
                    DiskConfig(policy="uniform", uniform_steps=n, reuse=reuse, **base),
                )
            )
    for reuse in ("hold", "linear"):
        for c in cfg.max_skips:
            for th in cfg.thetas:
                specs.append(
                    Spec(
                        f"disk theta={th:g} C_max={c}, {reuse}",
                        "disk",
                        DiskConfig(theta=th, max_skips=c, reuse=reuse, **base),
                    )
                )
    for reuse in ("hold", "linear"):
        specs.append(
            Spec(
                f"ancestor (gate none, no seeding), {reuse}",
                "ancestor",
                DiskConfig(gate="none", gamma=0.0, lambda_=0.0, reuse=reuse, **base),
            )
        )
    # the gate variants at the default theta and C_max, and gate none across theta (equal-cost curve)
    d = DiskConfig()
    for reuse in ("hold", "linear"):
        for gate in GATE_VARIANTS:
            specs.append(
                Spec(gate_label(gate, d.theta, d.max_skips, reuse), "gate", DiskConfig(gate=gate, reuse=reuse, **base))
            )
    for th in cfg.thetas:
        if th != d.theta:
            specs.append(
                Spec(gate_label("none", th, d.max_skips, "hold"), "gate", DiskConfig(gate="none", theta=th, **base))
            )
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
    ctrl = BranchController(
        DiskConfig(diffusion_steps=k), torch.full((b,), 3), torch.full((b,), 0.01, dtype=torch.float64), b
    )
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
    disk = DiskConfig(diffusion_steps=k)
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


def print_estimate(report: dict) -> None:
    """What ``--estimate`` prints of an evaluation's plan: each run and the estimated total."""
    for r in report["plan"]:
        print(f"  {r['label']}: {r['samples']} samples x {r['steps']} rollout steps, ~{r['estimate_s']:.0f} s")
    print(
        f"estimated running time: {report['estimate_s'] / 60:.1f} min ({len(report['plan'])} runs) at "
        f"{report['machine']['torch_threads']} torch thread(s) and the machine's load now; "
        f"about {report['estimate_idle_s'] / 60:.1f} min on an idle machine"
    )
