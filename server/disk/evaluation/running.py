"""Running the plan: batched closed-loop rollouts with the progress bar, and the per-unit metrics
(frame MSE, patch seams, constant-velocity baseline, driving scores, decision counts)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from disk_client.geometry import integrate_deltas
from disk_client.protocol import BRANCHES, DiskConfig

from ..models.poses import constant_velocity_poses
from ..orchestration import RolloutEngine
from ..orchestration.controller import BranchRecord
from ..world.scoring import score_path
from .plan import Costs, EvalConfig, expected_evals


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
    def __init__(self, cfg: EvalConfig, engine: RolloutEngine, model, costs: Costs | None, bar) -> None:
        self.cfg, self.engine, self.model, self.costs, self.bar = cfg, engine, model, costs, bar

    def tick(self, n: int, config: DiskConfig) -> None:
        if self.bar is not None and self.costs is not None:
            e = expected_evals(config)
            inc = self.costs.step(n, e, e)
            if self.bar.n + inc > self.bar.total:  # the estimate was short: grow the bar, never overfill it
                self.bar.total = self.bar.n + inc
            self.bar.update(inc)

    def rollout(
        self, frames: np.ndarray, poses: np.ndarray, seeds: Sequence[int], config: DiskConfig, steps: int, label: str
    ) -> Run:
        """``steps`` closed-loop rollout steps of every sample (engine batches of ``cfg.batch``)."""
        if self.bar is not None:
            self.bar.set_postfix_str(label[:48])
        b_all = len(seeds)
        out_f: list = []
        out_t: list = []
        recs: list[dict] = [{} for _ in range(steps)]
        evals: dict[str, list] = {b: [] for b in BRANCHES}
        timings: dict = {}
        t0 = time.perf_counter()
        chunks = [range(i, min(b_all, i + self.cfg.batch)) for i in range(0, b_all, self.cfg.batch)]
        per_chunk_records = []
        for ch in chunks:
            idx = list(ch)
            state = self.engine.start(
                torch.from_numpy(frames[idx]), torch.from_numpy(poses[idx]), [seeds[i] for i in idx]
            )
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
            frames=np.concatenate(out_f),
            trajectories=np.concatenate(out_t),
            evals={b: np.concatenate(v) for b, v in evals.items()},
            records=recs,
            timings={k: v.tolist() for k, v in timings.items()},
            seconds=time.perf_counter() - t0,
        )


def _cat_records(recs):
    if len(recs) == 1:
        return recs[0]
    cat = lambda name: torch.cat([getattr(r, name) for r in recs], dim=1)  # noqa: E731
    return BranchRecord(
        decisions=cat("decisions"),
        safety=cat("safety"),
        diffs=cat("diffs"),
        forced=cat("forced"),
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
    """``[n, 3]`` last frame-to-frame motions -> ``[n, horizon, 3]`` float64 poses relative to the
    current frame, the motion repeated (:func:`disk.models.poses.constant_velocity_poses`)."""
    return constant_velocity_poses(torch.from_numpy(np.asarray(last, np.float64)), horizon).numpy()


# the damping per frame of the constant-acceleration baseline, chosen on the training scenes' windows
# (0.9 of {1, 0.9, 0.8, 0.7, 0.5} gave the smallest L2 at 2 s and 3 s there)
CA_DAMPING = 0.9


def constant_acceleration(motions: np.ndarray, horizon: int, damping: float = CA_DAMPING) -> np.ndarray:
    """``[n, T >= 2, 3]`` context motions -> ``[n, horizon, 3]`` float64 poses relative to the
    current frame: a kinematic baseline stronger than constant velocity. The forward motion and
    the yaw per frame keep changing by the last change between frames, damped by ``damping`` per
    frame (the motion ``k`` frames ahead is ``last + change * sum_{j<=k} damping^j``); the lateral
    motion is held."""
    m = np.asarray(motions, np.float64)
    last, change = m[:, -1], m[:, -1] - m[:, -2]
    change[:, 1] = 0.0
    gain = np.cumsum(damping ** np.arange(1, horizon + 1))
    return integrate_deltas(last[:, None, :] + change[:, None, :] * gain[None, :, None])


def driving_scores(scenes, start, paths) -> dict:
    rows = [score_path(sc, start, paths[b]) for b, sc in enumerate(scenes)]
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def decision_counts(records: Sequence[dict], branch: str) -> dict:
    """Which rule made the decisions of ``branch`` (summed over samples and rollout steps):
    skips (each one the second-order test's), and how each run of skips ended: the cap, the test,
    the gate, a stall, or the end of the K steps; and, where the cap ended a run, how often the test
    would have allowed one more skip."""
    c = dict(
        skips=0,
        runs=0,
        ended_by_cap=0,
        ended_by_test=0,
        ended_by_gate=0,
        ended_by_stall=0,
        open_at_end=0,
        cap_while_test_passes=0,
        test_consulted=0,
        test_passed=0,
    )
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
