"""``disk calibrate``: measure the calibration of the calibrated step policies (``fixed``,
``teacache``, ``magcache``; :mod:`disk.orchestration.calibration`) on calibration scenes.

Closed-loop rollouts under full compute (policy ``none``) on validation scenes from
:data:`~disk.orchestration.calibration.CALIBRATION_OFFSET` on (the evaluations use the first
validation scenes, so the two never meet); every network evaluation's velocity is kept and, on a
model with probes, the first block's modulated input beside it. One file holds what all three
policies read::

    disk calibrate --policy fixed --scenes 8 --out tiny.calibration.json

With ``--search-budgets`` (policy ``fixed``), each branch's mask of each budget is then searched on
the same scenes (:func:`search_schedule`): starting from the density's placement, one computed step
at a time moves by 8, 4, 2, then 1 steps while that brings the branch's sample closer to full
compute (mean squared deviation, each candidate run through the engine's own sampler and ``fixed``
policy). ``--from FILE`` keeps an earlier calibration's measurements and only searches.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from disk_client.protocol import BRANCHES, CALIBRATED_POLICIES, DiskConfig

from ..models import load_world_model
from ..models.base import Cond
from ..orchestration import LocalNetworks, RolloutEngine
from ..orchestration.calibration import (
    CALIBRATION_OFFSET,
    BranchCalibration,
    Calibration,
    Schedule,
    branch_calibration,
    calibration_key,
)
from ..orchestration.policies import place_steps
from ..orchestration.rollout import BranchSampling, RolloutState, initial_noise, run_sync
from ..world import make_scenes, split_seeds, stacked_context


class RecordingNetworks(LocalNetworks):
    """The in-process networks, keeping every evaluation's velocity (and the probe of its input)
    per branch, in call order: under policy ``none`` one call per diffusion step."""

    def __init__(self, model, probes: bool) -> None:
        super().__init__(model)
        self.probes = probes
        self.calls: dict[str, list[tuple[torch.Tensor, torch.Tensor | None]]] = {b: [] for b in BRANCHES}
        self.conds: list[Cond] = []  # per rollout step the conditioning
        self.poses: list[torch.Tensor] = []  # per vision evaluation the pose it was conditioned on

    async def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        cond = await super().condition(latents, poses)
        self.conds.append({k: v.detach().cpu() for k, v in cond.items()})
        return cond

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        u = await super().trajectory(x, t, cond)
        p = await self.probe("trajectory", x, t, cond, None) if self.probes else None
        self.calls["trajectory"].append((u.detach().cpu(), None if p is None else p.detach().cpu()))
        return u

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        u = await super().vision(x, t, cond, pose)
        p = await self.probe("vision", x, t, cond, pose) if self.probes else None
        self.calls["vision"].append((u.detach().cpu(), None if p is None else p.detach().cpu()))
        self.poses.append(pose.detach().cpu())
        return u


@dataclass
class Case:
    """One branch's sampling problem on the calibration scenes, all rollout steps stacked: the
    initial noise, the conditioning (and the vision's pose), the grid and full compute's sample."""

    branch: str
    x: torch.Tensor
    cond: Cond
    pose: torch.Tensor | None
    grid: torch.Tensor
    reference: torch.Tensor | None = None


class ScheduleNetworks(LocalNetworks):
    """The in-process networks with the calibration under search in place of the model's."""

    def __init__(self, model, calibration: Calibration) -> None:
        super().__init__(model)
        self.candidate = calibration

    def calibration(self, branch: str) -> BranchCalibration | None:
        return self.candidate.branches[branch]


def sample_case(nets: LocalNetworks, case: Case, config: DiskConfig) -> torch.Tensor:
    """The branch's sample of ``case`` under ``config``, through the engine's own sampling loop."""
    b = case.x.shape[0]
    plan = BranchSampling(
        case.branch,
        config,
        torch.full((b,), config.warmup, dtype=torch.int64),
        torch.full((b,), config.theta, dtype=torch.float64),
        case.grid,
    )
    return run_sync(nets.sample(plan, case.x, case.cond, case.pose)).x


def search_schedule(
    deviation: Callable[[list[int]], float],
    k: int,
    starts: Sequence[Sequence[int]],
    seconds: float = math.inf,
    moves: Sequence[int] = (8, 4, 2, 1),
) -> tuple[list[int], float, list[int], float, int]:
    """Coordinate descent over masks of a fixed size: from the best of ``starts`` (ascending step
    lists, step 0 first), move one computed step (never step 0) by each of ``moves`` in turn, keep
    the first move that lowers ``deviation``, and go on until no move of that size does (or
    ``seconds`` have passed). Returns (steps, deviation, start steps, start deviation, candidates)."""
    t_end = time.perf_counter() + seconds
    tried = [(deviation(list(s)), list(s)) for s in starts]
    start_dev, start = min(tried, key=lambda v: v[0])
    best, pos, n = start_dev, list(start), len(tried)
    for d in moves:
        improved = True
        while improved and time.perf_counter() < t_end:
            improved = False
            for j in range(1, len(pos)):
                hi = pos[j + 1] if j + 1 < len(pos) else k
                for q in (pos[j] - d, pos[j] + d):
                    if not pos[j - 1] < q < hi:
                        continue
                    cand = [*pos[:j], q, *pos[j + 1 :]]
                    e = deviation(cand)
                    n += 1
                    if e < best:
                        best, pos, improved = e, cand, True
                        break
                if time.perf_counter() >= t_end:
                    break
    return pos, best, start, start_dev, n


def density_starts(cal: BranchCalibration, times: np.ndarray, n: int, order: int = 1) -> list[list[int]]:
    """The density's placements of ``n`` steps, keeping 2 / 3, 1 / 1 and 1 / 0 of the first / last."""
    dens = cal.density(order, times)
    out = {
        tuple(np.flatnonzero(place_steps(times, dens, n, f, last)).tolist())
        for f, last in ((2, 3), (1, 1), (1, 0))
        if f + last <= n
    }
    return [list(v) for v in sorted(out)]


def schedule_starts(cal: BranchCalibration, times: np.ndarray, k: int, order: int, n: int) -> list[list[int]]:
    """Where the search of a mask of ``n`` steps starts from (the best of these): the density's
    placements (:func:`density_starts`), the calibration's own mask of ``n`` where it has one (a
    search goes on from it), and its mask of ``n + 1`` less each step but step 0 (a larger mask's
    choice, one step fewer)."""
    starts = {tuple(v) for v in density_starts(cal, times, n, order)}
    own = cal.schedule(k, order, n)
    if own is not None:
        starts.add(tuple(own.steps))
    larger = cal.schedule(k, order, n + 1)
    if larger is not None:
        starts |= {tuple(larger.steps[:j] + larger.steps[j + 1 :]) for j in range(1, len(larger.steps))}
    return [list(v) for v in sorted(starts)]


def search_schedules(
    model,
    calibration: Calibration,
    cases: dict[str, Case],
    budgets: Sequence[int],
    reuse: str = "linear",
    seconds: float = 300.0,
    log: Callable[[str], None] = lambda s: None,
) -> Calibration:
    """``calibration`` with ``fixed``'s searched masks of ``budgets`` for each branch (K: the cases'
    grid), reuse rule ``reuse``."""
    nets = ScheduleNetworks(model, Calibration(calibration.model, dict(calibration.branches), calibration.meta))
    for b, case in cases.items():
        k = len(case.grid) - 1
        full = DiskConfig(policy="none", diffusion_steps=k)
        if case.reference is None:
            case.reference = sample_case(nets, case, full)
        times = np.asarray(case.grid.tolist()[:-1])
        for n in sorted(budgets, reverse=True):  # the larger masks first: each seeds the next smaller
            config = DiskConfig(policy="fixed", diffusion_steps=k, budget=n, reuse=reuse)  # type: ignore[arg-type]
            order = config.reuse_order
            base = calibration.branches[b]
            starts = schedule_starts(base, times, k, order, n)

            seen: dict[tuple[int, ...], float] = {}

            def deviation(
                steps: list[int], b=b, case=case, config=config, order=order, k=k, base=base, seen=seen
            ) -> float:
                key = tuple(steps)
                if key not in seen:
                    nets.candidate.branches[b] = base.with_schedule(Schedule(k, order, steps))
                    x = sample_case(nets, case, config)
                    assert case.reference is not None
                    seen[key] = float(((x.double() - case.reference.double()) ** 2).mean())
                return seen[key]

            t0 = time.perf_counter()
            dens = density_starts(base, times, n, order)
            steps, dev, _, _, tried = search_schedule(deviation, k, starts, seconds)
            dens_dev, dens_steps = min((deviation(v), v) for v in dens)
            found = Schedule(k, order, steps, density_steps=dens_steps, density_deviation=dens_dev, deviation=dev)
            calibration.branches[b] = calibration.branches[b].with_schedule(found)
            nets.candidate.branches[b] = calibration.branches[b]
            log(
                f"{b} budget {n} ({reuse}): deviation {dens_dev:.3g} (density) -> {dev:.3g} "
                f"({10 * math.log10(dens_dev / max(dev, 1e-300)):+.1f} dB), {tried} candidates, "
                f"{time.perf_counter() - t0:.0f} s: {steps}"
            )
    return calibration


def calibrate(
    model_name: str = "tiny",
    checkpoint: str | None = None,
    scenes: int = 8,
    steps: int = 2,
    diffusion_steps: int = 100,
    policy: str = "fixed",
    device: str = "cpu",
    command: str = "disk calibrate",
    base: Calibration | None = None,
    search_budgets: Sequence[int] = (),
    search_reuse: str = "linear",
    search_seconds: float = 300.0,
    search_samples: int = 8,
    log: Callable[[str], None] = lambda s: None,
) -> Calibration:
    """The calibration of a model from ``scenes`` calibration scenes x ``steps`` rollout steps
    (``base``: an earlier one whose measurements are kept), then ``fixed``'s masks of
    ``search_budgets`` searched on ``search_samples`` of those scenes' samples."""
    check_settings(policy, search_budgets, diffusion_steps)
    model = load_world_model(model_name, checkpoint, device).model
    probes = bool(getattr(model, "supports_probes", False)) and base is None
    if policy == "teacache" and not getattr(model, "supports_probes", False):
        raise ValueError(f"policy teacache: model {model_name} has no probes (no transformer blocks)")
    if base is not None and base.model != calibration_key(model):
        raise ValueError(f"from: the calibration was made for model {base.model!r}, not {calibration_key(model)!r}")
    nets = RecordingNetworks(model, probes)
    engine = RolloutEngine(model, nets)
    seeds = split_seeds("val", scenes, offset=CALIBRATION_OFFSET)
    world = make_scenes(seeds, model.codec.image_size)
    t = model.context_frames
    frames, poses = stacked_context(world, t - 1, t)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    t0 = time.perf_counter()
    rec = record_full_compute(engine, nets, state, steps, diffusion_steps)
    if base is None:
        meta = {
            "command": command,
            "scenes": seeds,
            "rollout_steps": steps,
            "diffusion_steps": diffusion_steps,
            "checkpoint": checkpoint or "packaged",
        }
        cal = measured_calibration(model, rec, probes, meta, t0)
    else:
        cal = Calibration(base.model, dict(base.branches), dict(base.meta))
    if not search_budgets:
        return cal
    total = scenes * steps
    rows = torch.from_numpy(np.unique(np.linspace(0, total - 1, min(search_samples, total)).round().astype(np.int64)))
    t1 = time.perf_counter()
    cal = search_schedules(model, cal, search_cases(nets, rec, rows), search_budgets, search_reuse, search_seconds, log)
    # every search that made or moved the masks, oldest first
    cal.meta["searches"] = [
        *cal.meta.get("searches", []),
        {
            "command": command,
            "scenes": seeds,
            "rollout_steps": steps,
            "samples": int(len(rows)),
            "reuse": search_reuse,
            "budgets": list(search_budgets),
            "seconds_each": search_seconds,
            "seconds": round(time.perf_counter() - t1, 1),
        },
    ]
    return cal


def check_settings(policy: str, search_budgets: Sequence[int], diffusion_steps: int) -> None:
    """Refuse a policy without a calibration, and a search other than ``fixed``'s or of a budget beyond K."""
    if policy not in CALIBRATED_POLICIES:
        raise ValueError(f"policy: one of {', '.join(CALIBRATED_POLICIES)}, got {policy!r}")
    if search_budgets and policy != "fixed":
        raise ValueError(f"search_budgets: only policy fixed has searched masks, got policy {policy!r}")
    for n in search_budgets:
        if not 1 <= n <= diffusion_steps:
            raise ValueError(f"search_budgets: each must be in [1, {diffusion_steps}] (diffusion_steps), got {n}")


@dataclass
class Recording:
    """What the full-compute rollouts left, per branch: every diffusion step's calls (velocity, probe) over
    the rollout steps, each rollout step's initial noise and the grid; per rollout step the pose of the
    first vision evaluation."""

    per_step: dict[str, list[list]]
    noise: dict[str, list[torch.Tensor]]
    lead: list[torch.Tensor]
    grids: dict[str, torch.Tensor]


def record_full_compute(
    engine: RolloutEngine, nets: RecordingNetworks, state: RolloutState, steps: int, diffusion_steps: int
) -> Recording:
    """``steps`` closed-loop rollout steps of ``state`` under full compute (policy ``none``), recorded."""
    model = engine.model
    config = DiskConfig(policy="none", diffusion_steps=diffusion_steps)
    per_step: dict[str, list[list]] = {b: [[] for _ in range(diffusion_steps)] for b in BRANCHES}
    noise: dict[str, list[torch.Tensor]] = {b: [] for b in BRANCHES}
    lead: list[torch.Tensor] = []
    for _ in range(steps):
        for b in BRANCHES:
            nets.calls[b].clear()
        shapes = {"trajectory": model.trajectory_shape, "vision": model.vision_shape}
        for b in BRANCHES:
            noise[b].append(torch.stack([initial_noise(s, state.step, b, shapes[b]) for s in state.seeds]))
        first_pose = len(nets.poses)
        engine.step(state, config)
        lead.append(nets.poses[first_pose])
        for b in BRANCHES:
            calls = nets.calls[b]
            if len(calls) != diffusion_steps:
                raise RuntimeError(f"{b}: expected {diffusion_steps} evaluations a rollout step, got {len(calls)}")
            for i, call in enumerate(calls):
                per_step[b][i].append(call)
    grids = {
        b: engine.grid(diffusion_steps, model.traj_len if b == "trajectory" else model.codec.tokens) for b in BRANCHES
    }
    return Recording(per_step, noise, lead, grids)


def measured_calibration(model, rec: Recording, probes: bool, meta: dict, t0: float) -> Calibration:
    """The calibration of each branch from the recorded velocities (and probes); its ``meta`` is
    ``meta``, the seconds since ``t0`` and whether it holds probes."""
    branches = {}
    for b in BRANCHES:
        times = np.asarray(rec.grids[b].tolist()[:-1])
        vel = [torch.cat([u for u, _ in step]) for step in rec.per_step[b]]
        pr = [torch.cat([p for _, p in step]) for step in rec.per_step[b]] if probes else None  # type: ignore[misc]
        branches[b] = branch_calibration(times, vel, pr)
    meta = {**meta, "seconds": round(time.perf_counter() - t0, 1), "probes": probes}
    return Calibration(model=calibration_key(model), branches=branches, meta=meta)


def search_cases(nets: RecordingNetworks, rec: Recording, rows: torch.Tensor) -> dict[str, Case]:
    """Each branch's sampling problem on the recorded samples ``rows`` (over scenes x rollout steps)."""
    cond = {k: torch.cat([c[k] for c in nets.conds]).index_select(0, rows) for k in nets.conds[0]}
    return {
        b: Case(
            b,
            torch.cat(rec.noise[b]).index_select(0, rows),
            cond,
            torch.cat(rec.lead).index_select(0, rows) if b == "vision" else None,
            rec.grids[b],
        )
        for b in BRANCHES
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="disk calibrate",
        description="measure the calibration of the calibrated step policies (fixed, teacache, magcache) on "
        "calibration scenes (disjoint from the evaluation's); one file serves all three",
    )
    p.add_argument(
        "--policy", choices=CALIBRATED_POLICIES, default="fixed", help="the policy it is for (default: fixed)"
    )
    p.add_argument("--scenes", type=int, default=8, help="calibration scenes (default: 8)")
    p.add_argument("--steps", type=int, default=2, help="closed-loop rollout steps per scene (default: 2)")
    p.add_argument("--diffusion-steps", type=int, default=100, help="K of the calibration runs (default: 100)")
    p.add_argument("--model", default="tiny", help="the world model (default: tiny)")
    p.add_argument("--checkpoint", default=None, help="its checkpoint (default: the packaged weights)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="the calibration file to write (JSON)")
    p.add_argument(
        "--from",
        dest="base",
        default=None,
        help="keep the measurements of this calibration file and only search fixed's masks (default: measure)",
    )
    p.add_argument(
        "--search-budgets",
        default="",
        help="policy fixed: comma-separated budgets whose masks are searched per branch (default: none)",
    )
    p.add_argument(
        "--search-reuse",
        choices=("hold", "linear", "taylor2"),
        default="linear",
        help="the reuse rule the masks are searched for (default: linear)",
    )
    p.add_argument("--search-seconds", type=float, default=300.0, help="at most this long per branch and budget")
    p.add_argument("--search-samples", type=int, default=8, help="samples of the calibration scenes searched on")
    args = p.parse_args(argv)
    for name in ("scenes", "steps", "diffusion_steps", "search_samples"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if not args.search_seconds > 0:
        p.error(f"--search-seconds: must be > 0, got {args.search_seconds}")
    try:
        budgets = [int(v) for v in args.search_budgets.split(",") if v.strip()]
    except ValueError:
        p.error(f"--search-budgets: comma-separated integers, got {args.search_budgets!r}")
    base = None
    if args.base is not None:
        try:
            with open(args.base) as f:
                base = Calibration.from_json(f.read(), source=args.base)
        except (OSError, ValueError) as e:
            p.error(f"--from: {e}")
    command = "disk calibrate " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        cal = calibrate(
            args.model,
            args.checkpoint,
            args.scenes,
            args.steps,
            args.diffusion_steps,
            args.policy,
            args.device,
            command,
            base=base,
            search_budgets=budgets,
            search_reuse=args.search_reuse,
            search_seconds=args.search_seconds,
            search_samples=args.search_samples,
            log=lambda line: print(line, file=sys.stderr, flush=True),
        )
    except ValueError as e:
        p.error(str(e))
    with open(args.out, "w") as f:
        f.write(cal.to_json())
    print(json.dumps({"out": args.out, **cal.meta}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
