"""The files of a rollout (``disk rollout`` and ``disk-client rollout`` write the same ones):
``frames/``, ``rollout.mp4`` (or ``.gif``), ``poses.json``, ``skip_patterns/``, ``trajectory.png``
and ``summary.json``, for one sample, from plain per-step data."""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

POSE_CONVENTION = (
    "x forward [m], y lateral [m, left +], yaw [deg, left +]; trajectory relative to the frame it was "
    "predicted from; 5 Hz"
)


def write_rollout_files(
    out: Path,
    sample: int,
    frames: np.ndarray,  # uint8 [S, H, W, 3] of the sample
    trajectories: np.ndarray,  # [S, 15, 3] of the sample
    step_entries: Sequence[dict],  # per step {"step", "gate", "warmup", "branches": {b: {"decisions", "safety"}}}
    summary: dict,
    truth: np.ndarray | None = None,  # the world's own path [S, 3] relative to the start frame
    video: bool = True,
) -> dict:
    from . import viz
    from .geometry import integrate_deltas

    out.mkdir(parents=True, exist_ok=True)
    viz.save_frames_png(frames, out / "frames")
    motions = trajectories[:, 0]
    doc = {
        "sample": sample,
        "convention": POSE_CONVENTION,
        "steps": [
            {"step": int(e["step"]), "motion": trajectories[j, 0].tolist(), "trajectory": trajectories[j].tolist()}
            for j, e in enumerate(step_entries)
        ],
        "path": integrate_deltas(motions).tolist(),
    }
    (out / "poses.json").write_text(json.dumps(doc, indent=1))
    if video:
        overlay = np.stack([viz.frame_with_trajectory(frames[j], trajectories[j]) for j in range(len(frames))])
        viz.save_video(overlay, out / "rollout.mp4", fps=5, scale=1)
        figs = out / "skip_patterns"
        figs.mkdir(exist_ok=True)
        for e in step_entries:
            viz.plot_skip_pattern(
                e, figs / f"step_{int(e['step']):03d}.png", title=f"rollout step {e['step']}: sample {sample}"
            )
        viz.plot_trajectory(list(motions), out / "trajectory.png", ground_truth=truth)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def evaluation_summary(k: int, evaluations: dict, timings: dict) -> dict:
    """``evaluations``: branch -> per step list of per-sample counts; ``timings``: name -> per step s."""
    mean = {b: statistics.fmean(statistics.fmean(v) for v in per) for b, per in evaluations.items()}
    return {
        "evaluations_per_step": evaluations,
        "mean_evaluations_per_step": mean,
        "reduction_vs_k": {b: k / m for b, m in mean.items()},
        "median_ms_per_step": {key.removesuffix("_s"): 1000.0 * statistics.median(v) for key, v in timings.items()},
        "timings_s": timings,
    }
