"""Traces in exactly the schema of ``disk-algorithm.md``, and their replay.

A trace describes one sample of a rollout. Floats are written with full precision (``json`` uses
``repr``), so that :func:`replay_trace` re-derives every decision, every safety flag, the summaries
and the seeding of each step from the recorded diffs and configuration alone, with the same
controller code the engine runs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from disk_client.protocol import BRANCHES, CALIBRATED_POLICIES, DiskConfig, StepEvent

from .calibration import BranchCalibration, Calibration
from .controller import BranchController, BranchRecord, gate_force
from .rollout import StepResult

COMPUTE, SKIP = "compute", "skip"


# the policies whose trace entries carry more than the contract's keys: what their rules read
SIGNAL_POLICIES = ("teacache", "first_block", "error_control")
GRID_POLICIES = ("fixed", "magcache", "error_control")


def _float_or_none(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def branch_entry(
    record: BranchRecord, sample: int, config: DiskConfig | None = None, extra: dict | None = None
) -> dict:
    """One branch of a trace step: the contract's keys, and for the policies beside DISK what
    their rules read (``signals``; ``grid`` and ``tolerance`` where the rule reads t or a tolerance;
    ``probes``: the partial calls)."""
    dec = record.decisions[:, sample].tolist()
    safe = record.safety[:, sample].tolist()
    out = {
        "decisions": [COMPUTE if m else SKIP for m in dec],
        "diffs": [float(d) for d in record.diffs[:, sample].tolist()],
        "safety": [bool(s) for s in safe],
        "summary": record.summaries()[sample].model_dump(exclude_none=True),
    }
    policy = None if config is None else config.policy
    if policy in SIGNAL_POLICIES and record.signals is not None:
        out["signals"] = [_float_or_none(v) for v in record.signals[:, sample].tolist()]
    if record.probes is not None and bool(record.probes[:, sample].any()):
        out["probes"] = int(record.probes[:, sample].sum())
    out.update(extra or {})
    return out


def step_entry(result: StepResult, sample: int, config: DiskConfig | None = None) -> dict:
    branches = {}
    for b in (b for b in BRANCHES if b in result.records):  # a driven step may run the vision alone
        extra: dict = {}
        if config is not None and config.policy in GRID_POLICIES and b in result.grids:
            extra["grid"] = [float(v) for v in result.grids[b].tolist()]
        if b in result.tolerance:
            extra["tolerance"] = float(result.tolerance[b][sample])
        branches[b] = branch_entry(result.records[b], sample, config, extra)
    return {
        "step": result.step,
        "warmup": int(result.warmup[sample]),
        "theta": float(result.theta[sample]),
        "beta": float(result.beta[sample]),
        "branches": branches,
    }


def build_trace(config: DiskConfig, steps: Iterable[StepResult], sample: int = 0) -> dict:
    """The trace of sample ``sample`` over the given rollout steps."""
    steps = list(steps)
    if steps and not 0 <= sample < steps[0].batch:
        raise ValueError(f"sample must be in [0, {steps[0].batch - 1}], got {sample}")
    return {"config": config.trace_config(), "steps": [step_entry(r, sample, config) for r in steps]}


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
    config: DiskConfig,
    warmup: int,
    theta: float,
    entry: dict,
    force: torch.Tensor | None,
    calibration: BranchCalibration | None,
) -> BranchRecord:
    grid = entry.get("grid")
    ctrl = BranchController(
        config,
        torch.tensor([warmup]),
        torch.tensor([theta], dtype=torch.float64),
        batch=1,
        grid=None if grid is None else torch.tensor(grid, dtype=torch.float64),
        calibration=calibration,
    )
    signals = entry.get("signals") or [None] * len(entry["diffs"])
    for i, (d, sig) in enumerate(zip(entry["diffs"], signals)):
        ctrl.replay(i, d, sig, None if force is None else force[i])
    return ctrl.record()


def replay_trace(trace: dict, calibration: Calibration | None = None) -> ReplayReport:
    """Replay a trace: decisions, safety flags, summaries, beta and the seeding of every step from
    the diffs and the configuration (and, for the policies beside DISK, the signals their rules
    read, the grid and the calibration: ``fixed``, ``teacache`` and ``magcache`` need
    ``calibration``). The first step's seeding (W_s, theta_s, a tolerance) is taken as recorded
    (it may continue a session); every later one must follow from the previous step."""
    config = DiskConfig.from_trace_config(trace["config"])
    k = config.diffusion_steps
    report = ReplayReport()
    if config.policy in CALIBRATED_POLICIES and calibration is None:
        report.mismatches.append(f"policy {config.policy}: its decisions need the calibration they were made with")
        return report
    prev_beta: float | None = None
    prev_tol: dict[str, float] = {}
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
        for b in (b for b in BRANCHES if b in entry["branches"]):
            br = entry["branches"][b]
            if len(br["diffs"]) != k or len(br["decisions"]) != k:
                report.mismatches.append(f"step {s} {b}: expected {k} diffs and decisions")
                continue
            own_theta = theta
            if config.policy == "error_control":
                own_theta = br.get("tolerance", theta)
                if b in prev_tol and own_theta != prev_tol[b]:
                    report.mismatches.append(f"step {s} {b}: tolerance {own_theta!r} != seeded {prev_tol[b]!r}")
                    own_theta = prev_tol[b]
            cal = None if calibration is None else calibration.branches[b]
            rec = _replay_branch(config, warmup, own_theta, br, force if b == "vision" else None, cal)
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
            summ = rec.summaries()[0].model_dump(exclude_none=True)
            if summ != br["summary"]:
                report.mismatches.append(f"step {s} {b}: summary {br['summary']} != replay {summ}")
            if summ.get("tolerance") is not None:
                prev_tol[b] = summ["tolerance"]
        if len(records) == len(entry["branches"]) and "vision" in records:
            beta = max(r.summaries()[0].safety_ratio for r in records.values())
            if beta != entry["beta"]:
                report.mismatches.append(f"step {s}: beta {entry['beta']!r} != replay {beta!r}")
            prev_beta = beta
    return report


def step_trace(config: DiskConfig, result: StepResult, sample: int) -> dict:
    """The trace of one streamed rollout step (:class:`~disk_client.protocol.StepTrace` as JSON): the
    config and the step entry of ``sample`` (a client assembles a whole trace from these)."""
    return {"config": config.trace_config(), "step": step_entry(result, sample, config)}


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
        probes={b: result.probes(b).tolist() for b in BRANCHES} if result.probed else None,
        decisions={
            b: ["".join("C" if m else "S" for m in col) for col in result.records[b].decisions.T.tolist()]
            if b in result.records
            else [""] * result.batch  # a driven step that ran the vision alone
            for b in BRANCHES
        },
        gate_triggers=result.gate_triggers().tolist(),
        network_calls=result.network_calls,
        timings=result.timings,
    )


def step_info(result: StepResult, session_id: str | None = None) -> dict:
    """:func:`step_event` as a JSON document (unset fields left out): Triton's ``STEP`` output."""
    return step_event(result, session_id).model_dump(mode="json", exclude_none=True)
