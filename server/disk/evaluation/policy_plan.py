"""What ``disk eval-policies`` runs: the settings grid (:class:`PolicyEvalConfig`), one :class:`PolicySpec`
per row (:func:`policy_specs`), the budget rows at DISK's measured cost (:func:`third_budget_specs`),
the K-scaling study's settings and the plan the running time is estimated from; the targets' thresholds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, get_args

from disk_client.protocol import ADAPTIVE_POLICIES, BUDGET_POLICIES, POLICY_CORRECTOR, DiskConfig, Policy

from . import stats
from .plan import Plan, disk_label, expected_evals

SECTION = "policies"
REFERENCE = "none (full compute)"
BASELINE = "disk defaults"
OWN_POLICIES = ("disk", "none", "uniform")
# every other policy the protocol names gets its own family (one entry per policy name)
OTHER_POLICIES = tuple(p for p in get_args(Policy) if p not in OWN_POLICIES)

# the targets of the issue
TARGET_A_GAIN_DB = 15.0  # (a) frame PSNR over DISK at <= DISK's evaluations + TARGET_A_SLACK per branch
TARGET_A_SLACK = 1.0
TARGET_A_L2_RATIO = 0.05  # (a) trajectory deviation <= 0.05 x DISK's
TARGET_B_SHARE = 1 / 3  # (b) at a third of DISK's evaluations ...
TARGET_B_L2_RATIO = 0.5  # ... PSNR no worse than DISK, trajectory deviation <= 0.5 x DISK's
EQUAL_COST_SHARE = 0.1  # (c) equal cost: total evaluations within 10% of each other
TARGET_D_SHARE = 0.9  # (d) wall speedup >= 0.9 x the evaluation reduction, per branch


@dataclass
class PolicyEvalConfig:
    """The settings grid of ``disk eval-policies``: everything it runs is named here."""

    scenes: int = 32
    steps: int = 3  # closed-loop rollout steps of every setting
    diffusion_steps: int = 100
    batch: int = 16  # samples per engine batch
    resamples: int = stats.RESAMPLES
    # DISK beside its defaults: (theta, C_max, reuse)
    disk_variants: tuple = ((0.01, 4, "linear"),)
    uniform_fractions: tuple = (0.1, 0.3)  # uniform N = fraction x K
    budget_fractions: tuple = (0.1, 0.2, 0.3)  # fixed and error_control: budget = fraction x K
    budget_reuses: tuple = ("linear", "taylor2")
    # fixed: the same budgets with these reuse rules placed by the calibrated density (keeping the
    # policy's first / last steps) beside the searched masks the calibration holds for them
    density_reuses: tuple = ("linear",)
    # fixed and error_control at DISK's measured cost (+ target a's slack), with these reuse rules
    disk_cost_reuses: tuple = ("linear",)
    # the threshold sweep of each adaptive policy beside its default (each reads its own scale of
    # threshold; the defaults, docs/policies.md: teacache 0.05, magcache 0.06, first_block 0.08,
    # error_control 0.03)
    thresholds: dict = field(
        default_factory=lambda: {
            "teacache": (0.03, 0.1),
            "magcache": (0.03, 0.12),
            "first_block": (0.05, 0.12),
            "error_control": (0.01, 0.1),
        }
    )
    # beside each policy's defaults and its budgets at DISK's cost and a third of it, the same without
    # the corrector where the policy's default turns it on (what the corrector itself is worth)
    without_corrector: bool = True
    scaling_ks: tuple = (50, 100, 200, 400)
    scaling_scenes: int = 8
    scaling_steps: int = 1
    model: str = "tiny"
    checkpoint: str | None = None
    device: str = "cpu"
    threads: int | None = None
    seed_offset: int = 0
    json: str | None = None
    out: str | None = "BENCHMARKS.md"
    figure: str | None = "docs/figures/policies_pareto.png"
    command: str = "disk eval-policies"
    quick: bool = False

    def of_k(self, fractions: Sequence[float], k: int | None = None) -> list[int]:
        """Step counts ``fraction x K`` (at least 1, at most K, each once)."""
        k = self.diffusion_steps if k is None else k
        return sorted({min(k, max(1, round(f * k))) for f in fractions})


QUICK: dict[str, Any] = dict(
    scenes=2,
    steps=2,
    diffusion_steps=20,
    resamples=200,
    disk_variants=((0.03, 4, "hold"),),
    uniform_fractions=(0.25,),
    budget_fractions=(0.3,),
    budget_reuses=("linear",),
    density_reuses=(),
    disk_cost_reuses=(),
    thresholds={"teacache": (0.2,), "magcache": (0.12,), "error_control": (0.03,)},
    scaling_ks=(10, 20),
    scaling_scenes=2,
)


@dataclass(frozen=True)
class PolicySpec:
    """One row of the comparison: ``settings`` are DiskConfig fields (K is the plan's)."""

    label: str
    family: str  # reference | disk | uniform | one of OTHER_POLICIES
    settings: dict

    def config(self, k: int) -> DiskConfig:
        """The validated settings at K = ``k`` (raises a ValueError where they do not validate)."""
        return DiskConfig.model_validate({"diffusion_steps": k, **self.settings})


def policy_specs(cfg: PolicyEvalConfig) -> list[PolicySpec]:
    """Everything the comparison runs, the reference first and DISK's defaults second. A new
    setting is one more entry; a new policy name in the protocol gets its defaults (and its budget
    and threshold sweeps where it takes them) by itself."""
    specs = [PolicySpec(REFERENCE, "reference", {"policy": "none"}), PolicySpec(BASELINE, "disk", {})]
    for theta, c, reuse in cfg.disk_variants:
        specs.append(PolicySpec(disk_label(theta, c, reuse), "disk", dict(theta=theta, max_skips=c, reuse=reuse)))
    for n in cfg.of_k(cfg.uniform_fractions):
        specs.append(PolicySpec(f"uniform N={n}", "uniform", dict(policy="uniform", uniform_steps=n)))
    for p in OTHER_POLICIES:
        specs.append(PolicySpec(f"{p} (defaults)", p, {"policy": p}))
        if cfg.without_corrector and POLICY_CORRECTOR.get(p):
            specs.append(uncorrected(specs[-1]))
        if p in BUDGET_POLICIES:
            for n in cfg.of_k(cfg.budget_fractions):
                for reuse in cfg.budget_reuses:
                    specs.append(budget_spec(p, n, reuse))
                if p == "fixed":
                    specs += [density_spec(n, reuse, cfg.diffusion_steps) for reuse in cfg.density_reuses]
        if p in ADAPTIVE_POLICIES:
            for v in cfg.thresholds.get(p, ()):
                specs.append(PolicySpec(f"{p} threshold={v:g}", p, dict(policy=p, threshold=float(v))))
    return specs


def uncorrected(spec: PolicySpec) -> PolicySpec:
    """The same setting with the corrector off."""
    return PolicySpec(f"{spec.label}, no corrector", spec.family, {**spec.settings, "corrector": False})


def budget_spec(policy: str, n: int, reuse: str, note: str = "") -> PolicySpec:
    return PolicySpec(f"{policy} budget={n}{note}, {reuse}", policy, dict(policy=policy, budget=n, reuse=reuse))


def density_spec(n: int, reuse: str, k: int) -> PolicySpec:
    """``fixed`` with ``n`` steps placed by the calibrated density, not a searched mask: the
    request names the policy's own keeps (which a searched mask does not take)."""
    from ..orchestration.policies import resolve

    s = resolve(DiskConfig(policy="fixed", diffusion_steps=k, budget=n))
    keeps = dict(keep_first=s.keep_first, keep_last=s.keep_last)
    label = f"fixed budget={n}, {reuse}, density (keep {s.keep_first} / {s.keep_last})"
    return PolicySpec(label, "fixed", dict(policy="fixed", budget=n, reuse=reuse, **keeps))


def third_budget(disk_evals: dict) -> int:
    """The budget at a third of DISK's evaluations (of its cheaper branch, so both branches are at most
    a third of DISK's)."""
    return max(1, math.floor(min(disk_evals.values()) * TARGET_B_SHARE))


def disk_budget(disk_evals: dict) -> int:
    """The largest budget within target (a)'s cost: DISK's evaluations + the slack, on its cheaper branch."""
    return max(1, math.floor(min(disk_evals.values()) + TARGET_A_SLACK))


def third_budget_specs(cfg: PolicyEvalConfig, disk_evals: dict) -> list[PolicySpec]:
    """The budget policies at a third of DISK's measured evaluations (target b) and at DISK's own
    (target a, the reuse rules of ``disk_cost_reuses``), each unless the grid has it."""
    grid = cfg.of_k(cfg.budget_fractions)
    n = third_budget(disk_evals)
    out: list[PolicySpec] = []
    if n not in grid:
        out += [
            budget_spec(p, n, r, " (DISK / 3)")
            for p in OTHER_POLICIES
            if p in BUDGET_POLICIES
            for r in cfg.budget_reuses
        ]
    m = min(disk_budget(disk_evals), cfg.diffusion_steps)
    if m not in grid and m != n:
        out += [
            budget_spec(p, m, r, " (DISK's)")
            for p in OTHER_POLICIES
            if p in BUDGET_POLICIES
            for r in cfg.disk_cost_reuses
        ]
    if cfg.without_corrector:
        out += [uncorrected(sp) for sp in out if POLICY_CORRECTOR.get(sp.family)]
    return out


def scaling_specs() -> list[PolicySpec]:
    """The K-scaling study: full compute, DISK's defaults, and every other policy at its defaults."""
    out = [PolicySpec(REFERENCE, "reference", {"policy": "none"}), PolicySpec(BASELINE, "disk", {})]
    out += [PolicySpec(f"{p} (defaults)", p, {"policy": p}) for p in ("uniform", *OTHER_POLICIES)]
    return out


def guess_evals(config: DiskConfig) -> float:
    """A prior guess of the evaluations per branch and rollout step (for the time estimate only)."""
    return float(config.budget) if config.budget is not None else expected_evals(config)


def config_key(spec: PolicySpec, k: int) -> str | None:
    """What identifies a setting's runs at K = ``k`` (None: its settings do not validate)."""
    try:
        return spec.config(k).model_dump_json()
    except ValueError:
        return None


def scaling_reuses(cfg: PolicyEvalConfig) -> bool:
    """Whether the K-scaling study at the comparison's own K takes the comparison's runs (its scenes
    and rollout steps are a prefix of the comparison's: the same rollouts under the same noise)."""
    return cfg.scaling_scenes <= cfg.scenes and cfg.scaling_steps <= cfg.steps


def build_plan(cfg: PolicyEvalConfig, specs: Sequence[PolicySpec]) -> Plan:
    runs = []
    main = {config_key(sp, cfg.diffusion_steps) for sp in specs}
    for k, n, steps, group in [(cfg.diffusion_steps, cfg.scenes, cfg.steps, specs)] + [
        (k, cfg.scaling_scenes, cfg.scaling_steps, scaling_specs()) for k in cfg.scaling_ks
    ]:
        for sp in group:
            key = config_key(sp, k)
            if group is not specs and k == cfg.diffusion_steps and scaling_reuses(cfg) and key in main:
                continue
            e = guess_evals(sp.config(k)) if key is not None else 0.0
            runs.append((f"{sp.label} (K={k})", n, steps, e, e))
    return Plan(runs)
