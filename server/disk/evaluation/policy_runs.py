"""Running ``disk eval-policies``: the probing engine, one setting's rollout (or why it is unavailable),
every setting against full compute (:func:`compare`, the Pareto fronts) and the K-scaling study."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from disk_client.protocol import BRANCHES, DiskConfig, SeedState

from ..orchestration import RolloutEngine
from ..orchestration.rollout import RolloutState, StepResult
from ..world import make_scenes, stacked_context
from . import stats
from .loops import deviation, summarize_deviation
from .plan import val_seeds
from .policy_plan import (
    BASELINE,
    REFERENCE,
    PolicyEvalConfig,
    PolicySpec,
    config_key,
    scaling_reuses,
    scaling_specs,
    third_budget_specs,
)
from .running import Run, Runner

# identical frames have MSE 0 (PSNR +inf): every per-step MSE is floored at the MSE of this PSNR, far
# above what one differing uint8 value in a frame gives
PSNR_CAP_DB = 120.0
MSE_FLOOR = 255.0**2 / 10 ** (PSNR_CAP_DB / 10)
# what a policy the engine does not run yet raises (today's controller asserts on a policy it lacks)
UNAVAILABLE = (NotImplementedError, ValueError, AssertionError)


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
