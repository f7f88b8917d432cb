"""``disk eval-policies`` (``make eval-policies``): the step policies compared against full compute.

Every policy runs closed loop on the same validation scenes (seeds from 1 000 000 on) with the same
noise; the reference is policy ``none`` (every diffusion step computed) and every paired interval is
taken against DISK's defaults. What runs is :func:`policy_specs` (one :class:`PolicySpec` per row:
label, family, the :class:`~disk_client.protocol.DiskConfig` settings) on the grid of
:class:`PolicyEvalConfig`; a policy the protocol names but the engine does not run yet (its settings
do not validate, or its rollout raises ``NotImplementedError``, ``ValueError`` or, from today's
controller, ``AssertionError``) is reported ``unavailable: <why>`` and the rest still runs.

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
import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, get_args

import numpy as np
import torch

from disk_client.protocol import ADAPTIVE_POLICIES, BRANCHES, BUDGET_POLICIES, DiskConfig, Policy, SeedState

from ..models import load_world_model
from ..orchestration import RolloutEngine
from ..orchestration.rollout import RolloutState, StepResult
from ..reporting import stamp, write_section
from ..world import make_scenes, stacked_context
from . import stats
from .loops import deviation, summarize_deviation
from .plan import Costs, EvalConfig, Plan, disk_label, expected_evals, measure_costs, print_estimate, val_seeds
from .running import Run, Runner

SECTION = "policies"
REFERENCE = "none (full compute)"
BASELINE = "disk defaults"
# identical frames have MSE 0 (PSNR +inf): every per-step MSE is floored at the MSE of this PSNR, far
# above what one differing uint8 value in a frame gives
PSNR_CAP_DB = 120.0
MSE_FLOOR = 255.0**2 / 10 ** (PSNR_CAP_DB / 10)
OWN_POLICIES = ("disk", "none", "uniform")
# every other policy the protocol names gets its own family (one entry per policy name)
OTHER_POLICIES = tuple(p for p in get_args(Policy) if p not in OWN_POLICIES)
FIXED_SCHEDULES = ("fixed", "uniform")
# what a policy the engine does not run yet raises (today's controller asserts on a policy it lacks)
UNAVAILABLE = (NotImplementedError, ValueError, AssertionError)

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


# -- what runs -----------------------------------------------------------------------------------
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
    out = []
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


# -- running -------------------------------------------------------------------------------------
class ProbingEngine(RolloutEngine):
    """The rollout engine, keeping each step's probes per branch (a probing policy's record carries
    ``probes``: a fraction of an evaluation per diffusion step [K, B], or per sample [B]), and the
    encoded context of every scene: each setting starts from the same latents, encoded once before
    any setting is timed (:func:`scene_context`)."""

    def __init__(self, model) -> None:
        super().__init__(model)
        self.probes: list[dict[str, np.ndarray]] = []
        self._latents: dict[bytes, torch.Tensor] = {}

    def start(
        self,
        frames: torch.Tensor,
        poses: torch.Tensor,
        seeds: Sequence[int],
        seed_states: Sequence[SeedState | None] | None = None,
        start_step: int = 0,
    ) -> RolloutState:
        keys = [hashlib.blake2b(f.numpy().tobytes(), digest_size=16).digest() for f in frames.cpu()]
        missing = [i for i, key in enumerate(keys) if key not in self._latents]
        if missing:
            state = super().start(frames[missing], poses[missing], [seeds[i] for i in missing])
            self._latents.update({keys[i]: lat.clone() for i, lat in zip(missing, state.latents)})
        self._check_context(frames, poses, seeds)
        latents = torch.stack([self._latents[key] for key in keys])
        return self.start_from_latents(latents, poses, seeds, seed_states, start_step)

    def step(self, state: RolloutState, config: DiskConfig) -> StepResult:
        r = super().step(state, config)
        self.probes.append({b: probe_counts(r.records[b], r.batch) for b in BRANCHES})
        return r

    def take_probes(self, steps: int) -> dict[str, np.ndarray]:
        """The probes of the rollout just run (engine batches of ``steps`` steps each): [B, S] per branch."""
        got, self.probes = self.probes, []
        chunks = [got[i : i + steps] for i in range(0, len(got), steps)]
        return {b: np.concatenate([np.stack([s[b] for s in ch], axis=1) for ch in chunks]) for b in BRANCHES}


def probe_counts(record, batch: int) -> np.ndarray:
    """Probes per sample of one branch and rollout step (0 where the record carries none)."""
    p = getattr(record, "probes", None)
    if p is None:
        return np.zeros(batch)
    a = np.asarray(p, dtype=np.float64)
    if a.ndim == 0:
        return np.full(batch, float(a))
    return a.reshape(-1, batch).sum(0) if a.ndim >= 2 else a.reshape(batch)


@dataclass
class Outcome:
    run: Run
    probes: dict  # branch -> [B, S]
    steps: int

    def branch_seconds(self, branch: str) -> float:
        return float(np.sum(self.run.timings.get(f"{branch}_s", [0.0])))

    def head(self, scenes: int, steps: int) -> Outcome:
        """The first ``scenes`` scenes and ``steps`` rollout steps (records and timings: the whole run's)."""
        r = self.run
        run = replace(
            r,
            frames=r.frames[:scenes, :steps],
            trajectories=r.trajectories[:scenes, :steps],
            evals={b: v[:scenes, :steps] for b, v in r.evals.items()},
        )
        return Outcome(run, {b: v[:scenes, :steps] for b, v in self.probes.items()}, steps)


def unavailable(e: BaseException) -> str:
    msg = " ".join(str(e).split()) or type(e).__name__
    return f"unavailable: {msg[:300]}"


def attempt(runner: Runner, engine: ProbingEngine, context, spec: PolicySpec, k: int, steps: int) -> Outcome | str:
    """Roll out one setting, or say why it is unavailable."""
    frames, poses, seeds = context
    engine.probes.clear()
    try:
        run = runner.rollout(frames, poses, seeds, spec.config(k), steps, f"{spec.label} (K={k})")
    except UNAVAILABLE as e:
        engine.probes.clear()
        return unavailable(e)
    return Outcome(run, engine.take_probes(steps), steps)


def scene_context(engine: ProbingEngine, seeds: Sequence[int], batch: int):
    """The context frames, poses and seeds of the scenes, their latents encoded (in engine batches)."""
    model = engine.model
    scenes = make_scenes(seeds, image_size=model.codec.image_size)
    t = model.context_frames
    frames, poses = stacked_context(scenes, t - 1, t)
    for i in range(0, len(scenes), batch):
        engine.start(
            torch.from_numpy(frames[i : i + batch]), torch.from_numpy(poses[i : i + batch]), seeds[i : i + batch]
        )
    return frames, poses, [sc.seed for sc in scenes]


def units(o: Outcome, ref: Outcome) -> dict[str, np.ndarray]:
    """Per scene: frame MSE (floored) and trajectory L2 against the reference, the evaluations."""
    dev = deviation(o.run, ref.run, o.steps)
    dev["mse"] = np.maximum(dev["mse"], MSE_FLOOR)
    return {
        "mse_steps": dev["mse"],
        "l2_steps": dev["traj_l2"],
        "mse": dev["mse"].mean(1),
        "traj_l2": dev["traj_l2"].mean(1),
        "exact": np.array([bool((o.run.frames == ref.run.frames).all())]),
        **{f"evals_{b}": o.run.evals[b].mean(1) for b in BRANCHES},
    }


def fidelity(u: dict, rs: int) -> dict:
    """The deviation figures of one setting (PSNR capped at PSNR_CAP_DB; "exact": identical frames)."""
    dev = summarize_deviation({"mse": u["mse_steps"], "traj_l2": u["l2_steps"]}, rs)
    return {
        "exact": bool(u["exact"][0]),
        **dev,
        "evals": {b: stats.mean_ci(u[f"evals_{b}"], resamples=rs).as_dict() for b in BRANCHES},
    }


def ratio_or_none(a: np.ndarray, b: np.ndarray, rs: int) -> dict | None:
    """mean(a) / mean(b), paired, or None where mean(b) is 0."""
    if float(np.mean(b)) == 0.0:
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        return stats.ratio_ci(a, b, resamples=rs).as_dict()


def compare(
    cfg: PolicyEvalConfig,
    runner: Runner,
    engine: ProbingEngine,
    context,
    specs: Sequence[PolicySpec],
    done: dict[str, Outcome | str],
) -> dict:
    """Every setting against full compute; ``done`` gets each configuration's outcome (by config_key)."""
    k, s, rs = cfg.diffusion_steps, cfg.steps, cfg.resamples
    outcomes: dict[str, Outcome | str] = {}
    queue, families = list(specs), {sp.label: sp for sp in specs}
    i = 0
    while i < len(queue):
        sp = queue[i]
        i += 1
        try:
            key = sp.config(k).model_dump_json()
        except ValueError as e:
            outcomes[sp.label] = unavailable(e)
            continue
        if key not in done:  # the same configuration under two labels runs once
            done[key] = attempt(runner, engine, context, sp, k, s)
        o = outcomes[sp.label] = done[key]
        if sp.label == BASELINE and isinstance(o, Outcome):  # targets (a), (b): budgets at DISK's cost and a third
            b = o
            extra = third_budget_specs(cfg, {br: float(b.run.evals[br].mean()) for br in BRANCHES})
            queue += [e for e in extra if e.label not in families]
            families.update({e.label: e for e in extra})
    ref, base = outcomes[REFERENCE], outcomes[BASELINE]
    if isinstance(ref, str) or isinstance(base, str):
        raise RuntimeError(f"the reference and DISK's defaults must run: {ref if isinstance(ref, str) else base}")
    per_unit = {lab: units(o, ref) for lab, o in outcomes.items() if isinstance(o, Outcome)}
    bu = per_unit[BASELINE]
    rows: dict[str, dict] = {}
    for lab, o in outcomes.items():
        sp = families[lab]
        if isinstance(o, str):
            rows[lab] = {"family": sp.family, "settings": sp.settings, "status": o}
            continue
        u = per_unit[lab]
        ref_evals = {b: float(ref.run.evals[b].mean()) for b in BRANCHES}
        evals = {b: float(o.run.evals[b].mean()) for b in BRANCHES}
        speed = {b: ref.branch_seconds(b) / max(o.branch_seconds(b), 1e-12) for b in BRANCHES}
        reduction = {b: ref_evals[b] / max(evals[b], 1e-12) for b in BRANCHES}
        rows[lab] = {
            "family": sp.family,
            "settings": sp.settings,
            "status": "ok",
            "config": sp.config(k).trace_config(),
            **fidelity(u, rs),
            "probes": {b: float(o.probes[b].mean()) for b in BRANCHES},
            "ms_per_step": {
                "total": 1000 * o.run.seconds / s,
                **{b: 1000 * o.branch_seconds(b) / s for b in BRANCHES},
            },
            "wall_speedup": ref.run.seconds / max(o.run.seconds, 1e-12),
            "speedup": speed,
            "eval_reduction": reduction,
            "speedup_share": {b: speed[b] / reduction[b] for b in BRANCHES},
            "psnr_diff_vs_disk_db": stats.psnr_diff_ci(u["mse"], bu["mse"], resamples=rs).as_dict(),
            "traj_l2_ratio_vs_disk": ratio_or_none(u["traj_l2"], bu["traj_l2"], rs),
        }
    fronts(rows)
    return {
        "steps": s,
        "diffusion_steps": k,
        "reference": REFERENCE,
        "baseline": BASELINE,
        "psnr_cap_db": PSNR_CAP_DB,
        "rows": rows,
        "units": {
            lab: {
                key: v.tolist() for key, v in u.items() if key in ("mse", "traj_l2", *(f"evals_{b}" for b in BRANCHES))
            }
            for lab, u in per_unit.items()
        },
    }


def compared(rows: dict) -> list[str]:
    """The settings that ran, the reference left out."""
    return [lab for lab, r in rows.items() if r["status"] == "ok" and r["family"] != "reference"]


def fronts(rows: dict) -> None:
    labs = compared(rows)
    fv = stats.pareto_front(
        [rows[a]["evals"]["vision"]["value"] for a in labs], [rows[a]["psnr_db"]["value"] for a in labs]
    )
    ft = stats.pareto_front(
        [rows[a]["evals"]["trajectory"]["value"] for a in labs],
        [rows[a]["traj_l2_m"]["value"] for a in labs],
        higher_is_better=False,
    )
    for a, v, t in zip(labs, fv, ft):
        rows[a]["front_vision"], rows[a]["front_trajectory"] = v, t


def scaling(cfg: PolicyEvalConfig, runner: Runner, engine: ProbingEngine, done: dict[str, Outcome | str]) -> dict:
    """Each K of the study: the small set of policies against full compute at that K (at the
    comparison's own K, the comparison's runs ``done`` where they hold the setting)."""
    n, steps = cfg.scaling_scenes, cfg.scaling_steps
    seeds = val_seeds(n, cfg.seed_offset)
    context = scene_context(engine, seeds, cfg.batch)
    rs, out = cfg.resamples, {}

    def outcome(sp: PolicySpec, k: int) -> Outcome | str:
        key = config_key(sp, k)
        if k == cfg.diffusion_steps and scaling_reuses(cfg) and key in done:
            o = done[key]
            return o if isinstance(o, str) else o.head(n, steps)
        return attempt(runner, engine, context, sp, k, steps)

    for k in cfg.scaling_ks:
        specs = scaling_specs()
        ref = outcome(specs[0], k)
        if isinstance(ref, str):
            raise RuntimeError(f"full compute must run at K={k}: {ref}")
        rows: dict[str, dict] = {}
        for sp in specs:
            o = ref if sp.label == REFERENCE else outcome(sp, k)
            if isinstance(o, str):
                rows[sp.label] = {"family": sp.family, "status": o}
                continue
            f = fidelity(units(o, ref), rs)
            rows[sp.label] = {
                "family": sp.family,
                "status": "ok",
                **{key: f[key] for key in ("exact", "evals", "psnr_db", "traj_l2_m")},
                "eval_share": {b: f["evals"][b]["value"] / k for b in BRANCHES},
            }
        out[str(k)] = rows
    reused = cfg.diffusion_steps if scaling_reuses(cfg) and cfg.diffusion_steps in cfg.scaling_ks else None
    return {"scenes": seeds, "steps": steps, "ks": list(cfg.scaling_ks), "reused_k": reused, "rows": out}


# -- the targets ---------------------------------------------------------------------------------
def _v(d: dict | None, key: str = "value") -> float:
    return math.nan if d is None else float(d[key])


def _l2_within(row: dict, limit: float, key: str = "value") -> bool:
    r = row["traj_l2_ratio_vs_disk"]
    if r is None:  # DISK itself was exact on the trajectory: only an exact one is within any ratio
        return row["traj_l2_m"]["value"] == 0.0
    return float(r[key]) <= limit


def _pick(rows: dict, labels: list[str], met) -> str | None:
    """The candidate that meets the target, else the one closest (by its PSNR difference to DISK)."""
    if not labels:
        return None
    return max(labels, key=lambda a: (met(rows[a]), _v(rows[a]["psnr_diff_vs_disk_db"])))


def _summary(row: dict | None, label: str | None) -> dict:
    if row is None:
        return {"best": None}
    return {
        "best": label,
        "evals": {b: row["evals"][b]["value"] for b in BRANCHES},
        "psnr_diff_vs_disk_db": row["psnr_diff_vs_disk_db"],
        "traj_l2_ratio_vs_disk": row["traj_l2_ratio_vs_disk"],
    }


def targets(cfg: PolicyEvalConfig, comp: dict) -> dict:
    rows, unit, rs = comp["rows"], comp["units"], cfg.resamples
    disk = rows[BASELINE]
    disk_evals = {b: disk["evals"][b]["value"] for b in BRANCHES}
    others = [a for a in compared(rows) if a != BASELINE]
    out: dict = {}

    def met_a(r: dict, edge: bool = False) -> bool:
        g = r["psnr_diff_vs_disk_db"]
        if edge:
            return g["lo"] >= TARGET_A_GAIN_DB and _l2_within(r, TARGET_A_L2_RATIO, "hi")
        return g["value"] >= TARGET_A_GAIN_DB and g["lo"] > 0 and _l2_within(r, TARGET_A_L2_RATIO)

    cand = [a for a in others if all(rows[a]["evals"][b]["value"] <= disk_evals[b] + TARGET_A_SLACK for b in BRANCHES)]
    best = _pick(rows, cand, met_a)
    out["a"] = {
        "target": f"at <= DISK's evaluations + {TARGET_A_SLACK:g} per branch: frame PSNR - DISK's >= +{TARGET_A_GAIN_DB:g} dB "
        f"with the CI's lower bound > 0, and trajectory L2 <= {TARGET_A_L2_RATIO:g} x DISK's",
        "candidates": cand,
        **_summary(rows.get(best) if best else None, best),
        "met": bool(best and met_a(rows[best])),
        "met_with_ci": bool(best and met_a(rows[best], edge=True)),
    }

    def met_b(r: dict, edge: bool = False) -> bool:
        return r["psnr_diff_vs_disk_db"]["lo"] >= 0 and _l2_within(r, TARGET_B_L2_RATIO, "hi" if edge else "value")

    cand = [a for a in others if all(rows[a]["evals"][b]["value"] <= disk_evals[b] * TARGET_B_SHARE for b in BRANCHES)]
    best = _pick(rows, cand, met_b)
    out["b"] = {
        "target": "at <= a third of DISK's evaluations per branch: frame PSNR no worse than DISK's (the paired CI's lower "
        f"bound >= 0) and trajectory L2 <= {TARGET_B_L2_RATIO:g} x DISK's",
        "budget": third_budget(disk_evals),
        "candidates": cand,
        **_summary(rows.get(best) if best else None, best),
        "met": bool(best and met_b(rows[best])),
        "met_with_ci": bool(best and met_b(rows[best], edge=True)),
    }
    out["c"] = adaptive_vs_fixed(rows, unit, others, rs)
    share = {a: rows[a]["speedup_share"] for a in compared(rows)}
    ok = {a: all(v[b] >= TARGET_D_SHARE for b in BRANCHES) for a, v in share.items()}
    out["d"] = {
        "target": f"wall speedup per branch >= {TARGET_D_SHARE:g} x the evaluation reduction (reference / policy "
        "evaluations), every setting",
        "share": share,
        "met_by": [a for a, v in ok.items() if v],
        "not_met_by": [a for a, v in ok.items() if not v],
        "met": bool(ok) and all(ok.values()),
        "met_with_ci": None,  # timings are one measurement per setting: no interval
    }
    return out


def adaptive_vs_fixed(rows: dict, unit: dict, labels: list[str], rs: int) -> dict:
    """(c): every adaptive setting against the fixed schedule of the nearest total evaluations, paired;
    the best adaptive one is the one with the largest PSNR difference over its partner."""
    adaptive = [a for a in labels if rows[a]["family"] in ADAPTIVE_POLICIES]
    fixed = [a for a in labels if rows[a]["family"] in FIXED_SCHEDULES]
    base = {
        "target": "best adaptive policy (teacache, magcache, first_block, error_control) against the best fixed "
        "schedule (fixed, uniform) at equal cost (nearest evaluations over both branches), paired",
        "pairs": {},
    }
    if not adaptive or not fixed:
        note = "no available adaptive policy" if not adaptive else "no available fixed schedule"
        return {**base, "best": None, "winner": None, "met": False, "met_with_ci": False, "note": note}
    cost = {a: sum(rows[a]["evals"][b]["value"] for b in BRANCHES) for a in adaptive + fixed}
    pairs: dict[str, dict[str, Any]] = {}
    for a in adaptive:
        f = min(fixed, key=lambda x: (abs(cost[x] - cost[a]), -rows[x]["psnr_db"]["value"]))
        ua, uf = unit[a], unit[f]
        pairs[a] = {
            "fixed": f,
            "evals_diff": cost[a] - cost[f],
            "equal_cost": abs(cost[a] - cost[f]) <= EQUAL_COST_SHARE * max(cost[a], cost[f]),
            "psnr_diff_db": stats.psnr_diff_ci(ua["mse"], uf["mse"], resamples=rs).as_dict(),
            "traj_l2_diff_m": stats.paired_diff_ci(ua["traj_l2"], uf["traj_l2"], resamples=rs).as_dict(),
        }
    # the best adaptive setting among those with a fixed schedule at equal cost (else among all pairs)
    equal = [a for a in pairs if pairs[a]["equal_cost"]]
    best = max(equal or list(pairs), key=lambda a: pairs[a]["psnr_diff_db"]["value"])
    d: dict = pairs[best]["psnr_diff_db"]
    winner = "adaptive" if d["lo"] > 0 else "fixed" if d["hi"] < 0 else "neither (the CI holds 0)"
    return {
        **base,
        "pairs": pairs,
        "best": best,
        **pairs[best],
        "winner": winner,
        "met": d["value"] > 0,
        "met_with_ci": winner == "adaptive",
        "note": None
        if equal
        else f"no fixed schedule within {EQUAL_COST_SHARE:.0%} of any adaptive setting's "
        "evaluations: the nearest is used",
    }


# -- the command ---------------------------------------------------------------------------------
def evaluate(cfg: PolicyEvalConfig, progress: bool | None = None, estimate_only: bool = False) -> dict:
    from .runner import machine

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
    from .policies_report import figure, render
    from .report import result_command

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
