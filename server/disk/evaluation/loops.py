"""The targets, open loop (teacher-forced windows) and closed loop (rollouts under ``none`` and DISK's
defaults), and the deviation of a run from its full-compute reference."""

from __future__ import annotations

from typing import Any

import numpy as np

from disk_client.geometry import integrate_deltas
from disk_client.protocol import BRANCHES, DiskConfig

from ..world import stacked_context
from . import stats
from .metrics import l2_at_horizons
from .plan import SEAM_MARGIN, TARGET_L2_1S_RATIO, TARGET_PSNR_GAIN_DB, TARGET_SCORES, EvalConfig
from .running import Run, Runner, constant_acceleration, constant_velocity, driving_scores, frame_mse, seam_ratio


def open_loop(cfg: EvalConfig, run: Runner, model, scenes) -> dict:
    """Teacher-forced windows: one rollout step from the true context at ``windows`` frames of every
    scene; next-frame PSNR against copy-last, trajectory L2 against constant velocity."""
    t, h = model.context_frames, model.traj_len
    last = scenes[0].num_frames - h - 2
    idx = [int(v) for v in np.linspace(t - 1, min(last, t - 1 + 40 * cfg.windows), cfg.windows)]
    win = [(sc, i) for sc in scenes for i in idx]
    frames, poses = stacked_context([sc for sc, _ in win], [i for _, i in win], t)
    truth_next = np.stack([sc.frames(i + 1, 1)[0] for sc, i in win])
    truth_traj = np.stack([sc.future_poses(i, horizon=h) for sc, i in win]).astype(np.float64)
    seeds = [sc.seed * 16 + w for sc in scenes for w in range(len(idx))]  # one noise per window (windows <= 16)
    k = cfg.diffusion_steps
    out: dict[str, Any] = {"windows": len(win), "indices": idx, "units": {}}
    units = out["units"]
    units["copy-last"] = {"mse": frame_mse(frames[:, -1], truth_next)}
    cv = constant_velocity(poses[:, -1], h)
    units["constant velocity"] = {f"l2_{s}": v for s, v in l2_at_horizons(cv, truth_traj).items()}
    ca = constant_acceleration(poses, h)
    units["constant acceleration"] = {f"l2_{s}": v for s, v in l2_at_horizons(ca, truth_traj).items()}
    for label, c in (("none", DiskConfig(policy="none", diffusion_steps=k)), ("disk", DiskConfig(diffusion_steps=k))):
        r = run.rollout(frames, poses, seeds, c, 1, f"open loop: {label}")
        u = {"mse": frame_mse(r.frames[:, 0], truth_next)}
        u.update({f"l2_{s}": v for s, v in l2_at_horizons(r.trajectories[:, 0], truth_traj).items()})
        u["evals_trajectory"], u["evals_vision"] = r.evals["trajectory"][:, 0], r.evals["vision"][:, 0]
        units[label] = u
    rs = cfg.resamples
    n = units["none"]
    out["targets"] = open_loop_targets(units, rs)
    cau = units["constant acceleration"]
    out["constant_acceleration"] = {
        hz: {
            "value": stats.mean_ci(cau[f"l2_{hz}"], resamples=rs).as_dict(),
            "ratio": stats.ratio_ci(n[f"l2_{hz}"], cau[f"l2_{hz}"], resamples=rs).as_dict(),
        }
        for hz in ("1s", "2s", "3s")
        if f"l2_{hz}" in n
    }
    out["disk_vs_none"] = {
        "frame_psnr_diff_db": stats.psnr_diff_ci(units["disk"]["mse"], n["mse"], resamples=rs).as_dict(),
        **{
            f"{key}_diff_m": stats.paired_diff_ci(units["disk"][key], n[key], resamples=rs).as_dict()
            for key in n
            if key.startswith("l2_")
        },
        "evals": {b: float(units["disk"][f"evals_{b}"].mean()) for b in BRANCHES},
    }
    out["summary"] = {
        label: {
            key: (stats.psnr_ci(v, resamples=rs) if key == "mse" else stats.mean_ci(v, resamples=rs)).as_dict()
            for key, v in u.items()
            if not key.startswith("evals")
        }
        for label, u in units.items()
    }
    out["units"] = {label: {key: np.asarray(v).tolist() for key, v in u.items()} for label, u in units.items()}
    return out


def open_loop_targets(units: dict[str, dict], rs: int) -> dict:
    """The open-loop targets: next-frame PSNR against copy-last, trajectory L2 at each horizon against
    constant velocity (each where the model's trajectory reaches it)."""
    n, cl, cvu = units["none"], units["copy-last"], units["constant velocity"]
    targets = {}
    gain = stats.psnr_diff_ci(n["mse"], cl["mse"], resamples=rs)
    targets["next-frame PSNR"] = {
        "value": stats.psnr_ci(n["mse"], resamples=rs).as_dict(),
        "baseline": stats.psnr_ci(cl["mse"], resamples=rs).as_dict(),
        "baseline_name": "copy last frame",
        "diff": gain.as_dict(),
        "target": f"model - copy-last >= {TARGET_PSNR_GAIN_DB} dB",
        "met": gain.value >= TARGET_PSNR_GAIN_DB,
        "met_with_ci": gain.lo >= TARGET_PSNR_GAIN_DB,
    }
    for hz in ("1s", "2s", "3s"):
        key = f"l2_{hz}"
        if key not in n:
            continue
        ratio = stats.ratio_ci(n[key], cvu[key], resamples=rs)
        limit = TARGET_L2_1S_RATIO if hz == "1s" else 1.0
        targets[f"trajectory L2 at {hz}"] = {
            "value": stats.mean_ci(n[key], resamples=rs).as_dict(),
            "baseline": stats.mean_ci(cvu[key], resamples=rs).as_dict(),
            "baseline_name": "constant velocity",
            "diff": stats.paired_diff_ci(n[key], cvu[key], resamples=rs).as_dict(),
            "ratio": ratio.as_dict(),
            "target": f"model / constant velocity {'<=' if hz == '1s' else '<'} {limit:g}",
            "met": ratio.value <= limit if hz == "1s" else ratio.value < limit,
            "met_with_ci": ratio.hi <= limit if hz == "1s" else ratio.hi < limit,
        }
    return targets


def closed_loop(cfg: EvalConfig, run: Runner, model, scenes):
    """``steps`` closed-loop rollout steps under none (the targets; also the Pareto reference) and
    under DISK's defaults, from frame ``context_frames - 1`` of every scene."""
    t = model.context_frames
    start = t - 1
    frames, poses = stacked_context(scenes, start, t)
    seeds = [sc.seed for sc in scenes]
    k, rs = cfg.diffusion_steps, cfg.resamples
    truth_frames = np.stack([sc.frames(start + 1, cfg.steps) for sc in scenes])
    truth_paths = np.stack([sc.future_poses(start, horizon=cfg.steps) for sc in scenes]).astype(np.float64)
    ref = run.rollout(
        frames, poses, seeds, DiskConfig(policy="none", diffusion_steps=k), cfg.steps, "closed loop: none"
    )
    disk = run.rollout(frames, poses, seeds, DiskConfig(diffusion_steps=k), cfg.steps, "closed loop: disk")
    cv_paths = integrate_deltas(np.repeat(poses[:, -1:].astype(np.float64), cfg.steps, axis=1))
    patch = model.codec.image_size[0] // model.codec.grid[0]
    out: dict = {"steps": cfg.steps, "start": start, "patch": patch}
    scores = {
        "none": driving_scores(scenes, start, ref.paths),
        "disk": driving_scores(scenes, start, disk.paths),
        "constant velocity": driving_scores(scenes, start, cv_paths),
    }
    targets = {}
    for name, limit in TARGET_SCORES.items():
        v = stats.mean_ci(scores["none"][name], resamples=rs)
        targets[name] = {
            "value": v.as_dict(),
            "baseline": stats.mean_ci(scores["constant velocity"][name], resamples=rs).as_dict(),
            "baseline_name": "constant velocity driver",
            "target": f">= {limit}",
            "met": v.value >= limit,
            "met_with_ci": v.lo >= limit,
        }
    seams = seam_ratio(ref.frames, patch)
    seams_true = seam_ratio(truth_frames, patch)
    sr = stats.ratio_ci(seams, seams_true, resamples=rs)
    targets["patch seams"] = {
        "value": stats.mean_ci(seams, resamples=rs).as_dict(),
        "baseline": stats.mean_ci(seams_true, resamples=rs).as_dict(),
        "baseline_name": "the world's frames",
        "ratio": sr.as_dict(),
        "target": f"seam ratio / the world's <= {SEAM_MARGIN:g}",
        "met": sr.value <= SEAM_MARGIN,
        "met_with_ci": sr.hi <= SEAM_MARGIN,
    }
    out["targets"] = targets
    rows = {}
    for label, r in (("none", ref), ("disk", disk)):
        l2 = np.linalg.norm(r.paths[..., :2] - truth_paths[..., :2], axis=-1)  # [B, S]
        row = {
            "evals": {b: stats.mean_ci(r.evals[b].mean(1), resamples=rs).as_dict() for b in BRANCHES},
            "ms_per_step_all_scenes": {c.removesuffix("_s"): 1000 * float(np.median(v)) for c, v in r.timings.items()},
            "path_l2_m": stats.mean_ci(l2.mean(1), resamples=rs).as_dict(),
            "frame_psnr_db": stats.psnr_ci(frame_mse(r.frames, truth_frames), resamples=rs).as_dict(),
            "scores": {key: stats.mean_ci(v, resamples=rs).as_dict() for key, v in scores[label].items()},
        }
        rows[label] = row
    rows["constant velocity"] = {
        "path_l2_m": stats.mean_ci(
            np.linalg.norm(cv_paths[..., :2] - truth_paths[..., :2], axis=-1).mean(1), resamples=rs
        ).as_dict(),
        "scores": {key: stats.mean_ci(v, resamples=rs).as_dict() for key, v in scores["constant velocity"].items()},
    }
    dev = deviation(disk, ref, cfg.steps)
    rows["disk"]["deviation"] = summarize_deviation(dev, rs)
    out["rows"] = rows
    return out, ref


def deviation(run: Run, ref: Run, steps: int) -> dict:
    """Per scene and rollout step: the frame MSE and the mean (x, y) L2 of the predicted trajectory
    against full compute under the same noise."""
    f = run.frames[:, :steps].astype(np.float64) - ref.frames[:, :steps].astype(np.float64)
    mse = (f * f).reshape(*f.shape[:2], -1).mean(-1)  # [B, S]
    l2 = np.linalg.norm(run.trajectories[:, :steps, :, :2] - ref.trajectories[:, :steps, :, :2], axis=-1).mean(-1)
    return {"mse": mse, "traj_l2": l2}


def summarize_deviation(dev: dict, rs: int) -> dict:
    mse, l2 = dev["mse"], dev["traj_l2"]
    return {
        "psnr_db": stats.psnr_ci(mse.mean(1), resamples=rs).as_dict(),
        "traj_l2_m": stats.mean_ci(l2.mean(1), resamples=rs).as_dict(),
        "psnr_db_per_step": [stats.psnr_of_mse(mse[:, s]) for s in range(mse.shape[1])],
        "traj_l2_m_per_step": l2.mean(0).tolist(),
    }
