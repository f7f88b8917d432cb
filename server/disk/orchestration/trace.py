"""Traces in exactly the schema of ``disk-algorithm.md``, and their replay.

A trace describes one sample of a rollout. Floats are written with full precision (``json`` uses
``repr``), so that :func:`replay_trace` re-derives every decision, every safety flag, the summaries
and the seeding of each step from the recorded diffs and configuration alone, with the same
controller code the engine runs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..schemas import BRANCHES, DiskConfig, StepEvent
from .controller import BranchController, BranchRecord, gate_force
from .rollout import StepResult

COMPUTE, SKIP = "compute", "skip"


def branch_entry(record: BranchRecord, sample: int) -> dict:
    k = record.decisions.shape[0]
    dec = record.decisions[:, sample].tolist()
    safe = record.safety[:, sample].tolist()
    c = sum(dec)
    return {
        "decisions": [COMPUTE if m else SKIP for m in dec],
        "diffs": [float(d) for d in record.diffs[:, sample].tolist()],
        "safety": [bool(s) for s in safe],
        "summary": {"compute": c, "skip": k - c, "compute_ratio": c / k, "safety_ratio": sum(safe) / k},
    }


def step_entry(result: StepResult, sample: int) -> dict:
    return {
        "step": result.step,
        "warmup": int(result.warmup[sample]),
        "theta": float(result.theta[sample]),
        "beta": float(result.beta[sample]),
        "branches": {b: branch_entry(result.records[b], sample) for b in BRANCHES},
    }


def build_trace(config: DiskConfig, steps: Iterable[StepResult], sample: int = 0) -> dict:
    """The trace of sample ``sample`` over the given rollout steps."""
    steps = list(steps)
    if steps and not 0 <= sample < steps[0].batch:
        raise ValueError(f"sample must be in [0, {steps[0].batch - 1}], got {sample}")
    return {"config": config.trace_config(), "steps": [step_entry(r, sample) for r in steps]}


def write_trace(trace: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(trace, indent=1))
    return path


@dataclass
class ReplayReport:
    steps: int = 0
    decisions: int = 0
    mismatches: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.mismatches


def _replay_branch(
    config: DiskConfig, warmup: int, theta: float, diffs: Sequence[float], force: torch.Tensor | None
) -> BranchRecord:
    ctrl = BranchController(config, torch.tensor([warmup]), torch.tensor([theta], dtype=torch.float64), batch=1)
    for i, d in enumerate(diffs):
        ctrl.decide(i, None if force is None else force[i])
        ctrl.observe_diff(i, torch.tensor([d], dtype=torch.float32))
    return ctrl.record()


def replay_trace(trace: dict) -> ReplayReport:
    """Replay a trace: decisions, safety flags, summaries, beta and the seeding of every step from
    the diffs and the configuration. The first step's seeding (W_s, theta_s) is taken as recorded
    (it may continue a session); every later one must follow from the previous step's beta."""
    config = DiskConfig.from_trace_config(trace["config"])
    k = config.diffusion_steps
    report = ReplayReport()
    prev_beta: float | None = None
    for entry in trace["steps"]:
        s = entry["step"]
        report.steps += 1
        warmup, theta = entry["warmup"], entry["theta"]
        if prev_beta is not None:
            want_w = max(config.warmup, math.floor(config.gamma * prev_beta * k))
            want_theta = config.theta * (1 + config.lambda_ * prev_beta)
            if warmup != want_w:
                report.mismatches.append(f"step {s}: warmup {warmup} != seeded {want_w}")
            if theta != want_theta:
                report.mismatches.append(f"step {s}: theta {theta!r} != seeded {want_theta!r}")
            warmup, theta = want_w, want_theta
        records = {}
        force = None
        for b in BRANCHES:
            br = entry["branches"][b]
            if len(br["diffs"]) != k or len(br["decisions"]) != k:
                report.mismatches.append(f"step {s} {b}: expected {k} diffs and decisions")
                continue
            rec = _replay_branch(config, warmup, theta, br["diffs"], force if b == "vision" else None)
            records[b] = rec
            if b == "trajectory" and config.policy == "disk":
                force = gate_force(config.gate, rec)
            got = [COMPUTE if m else SKIP for m in rec.decisions[:, 0].tolist()]
            for i, (a, w) in enumerate(zip(br["decisions"], got)):
                report.decisions += 1
                if a != w:
                    report.mismatches.append(f"step {s} {b} i={i}: recorded {a}, replay {w}")
            safe = [bool(x) for x in rec.safety[:, 0].tolist()]
            if safe != br["safety"]:
                report.mismatches.append(f"step {s} {b}: safety flags differ")
            summ = rec.summaries()[0].model_dump()
            if summ != br["summary"]:
                report.mismatches.append(f"step {s} {b}: summary {br['summary']} != replay {summ}")
        if len(records) == 2:
            beta = max(records["vision"].summaries()[0].safety_ratio, records["trajectory"].summaries()[0].safety_ratio)
            if beta != entry["beta"]:
                report.mismatches.append(f"step {s}: beta {entry['beta']!r} != replay {beta!r}")
            prev_beta = beta
    return report


def step_trace(config: DiskConfig, result: StepResult, sample: int) -> dict:
    """The trace of one streamed rollout step (:class:`~disk_client.protocol.StepTrace` as JSON): the
    config and the step entry of ``sample`` (a client assembles a whole trace from these)."""
    return {"config": config.trace_config(), "step": step_entry(result, sample)}


def step_event(result: StepResult, session_id: str | None = None) -> StepEvent:
    """What a transport reports of one rollout step, for every sample (the wire's
    :class:`~disk_client.protocol.StepEvent`, without the frames and the trajectory, which each
    transport sends in its own encoding): the summaries to seed from, the seeding used, evaluations,
    decisions (one ``C``/``S`` string per sample and branch), gate triggers, network calls, timings."""
    return StepEvent(
        step=result.step,
        batch=result.batch,
        session_id=session_id,
        warmup=result.warmup.tolist(),
        theta=result.theta.tolist(),
        beta=result.beta.tolist(),
        seed_states=result.seed_states(),
        evaluations={b: result.evaluations(b).tolist() for b in BRANCHES},
        decisions={
            b: ["".join("C" if m else "S" for m in col) for col in result.records[b].decisions.T.tolist()]
            for b in BRANCHES
        },
        gate_triggers=result.gate_triggers().tolist(),
        network_calls=result.network_calls,
        timings=result.timings,
    )


def step_info(result: StepResult, session_id: str | None = None) -> dict:
    """:func:`step_event` as JSON (Triton's ``STEP`` output, the gateway backends' record)."""
    return step_event(result, session_id).model_dump(mode="json", exclude_none=True)
