"""``disk calibrate``: measure the calibration of the calibrated step policies (``fixed``,
``teacache``, ``magcache``; :mod:`disk.orchestration.calibration`) on calibration scenes.

Closed-loop rollouts under full compute (policy ``none``) on validation scenes from
:data:`~disk.orchestration.calibration.CALIBRATION_OFFSET` on (the evaluations use the first
validation scenes, so the two never meet); every network evaluation's velocity is kept and, on a
model with probes, the first block's modulated input beside it. One file holds what all three
policies read::

    disk calibrate --policy fixed --scenes 8 --out tiny.calibration.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch

from ..models import load_world_model
from ..models.base import Cond
from ..orchestration import LocalNetworks, RolloutEngine
from ..orchestration.calibration import (
    CALIBRATION_OFFSET,
    Calibration,
    branch_calibration,
    calibration_key,
)
from ..schemas import BRANCHES, CALIBRATED_POLICIES, DiskConfig
from ..world import make_scenes, split_seeds, stacked_context


class RecordingNetworks(LocalNetworks):
    """The in-process networks, keeping every evaluation's velocity (and the probe of its input)
    per branch, in call order: under policy ``none`` one call per diffusion step."""

    def __init__(self, model, probes: bool) -> None:
        super().__init__(model)
        self.probes = probes
        self.calls: dict[str, list[tuple[torch.Tensor, torch.Tensor | None]]] = {b: [] for b in BRANCHES}

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        u = await super().trajectory(x, t, cond)
        p = await self.probe("trajectory", x, t, cond, None) if self.probes else None
        self.calls["trajectory"].append((u.detach().cpu(), None if p is None else p.detach().cpu()))
        return u

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        u = await super().vision(x, t, cond, pose)
        p = await self.probe("vision", x, t, cond, pose) if self.probes else None
        self.calls["vision"].append((u.detach().cpu(), None if p is None else p.detach().cpu()))
        return u


def calibrate(
    model_name: str = "tiny",
    checkpoint: str | None = None,
    scenes: int = 8,
    steps: int = 2,
    diffusion_steps: int = 100,
    policy: str = "fixed",
    device: str = "cpu",
    command: str = "disk calibrate",
) -> Calibration:
    """The calibration of a model from ``scenes`` calibration scenes x ``steps`` rollout steps."""
    if policy not in CALIBRATED_POLICIES:
        raise ValueError(f"policy: one of {', '.join(CALIBRATED_POLICIES)}, got {policy!r}")
    model = load_world_model(model_name, checkpoint, device).model
    probes = bool(getattr(model, "supports_probes", False))
    if policy == "teacache" and not probes:
        raise ValueError(f"policy teacache: model {model_name} has no probes (no transformer blocks)")
    nets = RecordingNetworks(model, probes)
    engine = RolloutEngine(model, nets)
    seeds = split_seeds("val", scenes, offset=CALIBRATION_OFFSET)
    world = make_scenes(seeds, model.codec.image_size)
    t = model.context_frames
    frames, poses = stacked_context(world, t - 1, t)
    config = DiskConfig(policy="none", diffusion_steps=diffusion_steps)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    t0 = time.perf_counter()
    per_step: dict[str, list[list]] = {b: [[] for _ in range(diffusion_steps)] for b in BRANCHES}
    for _ in range(steps):
        for b in BRANCHES:
            nets.calls[b].clear()
        engine.step(state, config)
        for b in BRANCHES:
            calls = nets.calls[b]
            if len(calls) != diffusion_steps:
                raise RuntimeError(f"{b}: expected {diffusion_steps} evaluations a rollout step, got {len(calls)}")
            for i, call in enumerate(calls):
                per_step[b][i].append(call)
    branches = {}
    for b in BRANCHES:
        k_grid = engine.grid(diffusion_steps, model.traj_len if b == "trajectory" else model.codec.tokens)
        times = np.asarray(k_grid.tolist()[:-1])
        vel = [torch.cat([u for u, _ in step]) for step in per_step[b]]
        pr = [torch.cat([p for _, p in step]) for step in per_step[b]] if probes else None  # type: ignore[misc]
        branches[b] = branch_calibration(times, vel, pr)
    meta = {
        "command": command,
        "scenes": seeds,
        "rollout_steps": steps,
        "diffusion_steps": diffusion_steps,
        "checkpoint": checkpoint or "packaged",
        "seconds": round(time.perf_counter() - t0, 1),
        "probes": probes,
    }
    return Calibration(model=calibration_key(model), branches=branches, meta=meta)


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
    args = p.parse_args(argv)
    for name in ("scenes", "steps", "diffusion_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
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
        )
    except ValueError as e:
        p.error(str(e))
    with open(args.out, "w") as f:
        f.write(cal.to_json())
    print(json.dumps({"out": args.out, **cal.meta}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
