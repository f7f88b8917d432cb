"""The Pareto comparison (uniform, DISK, the single-branch ancestor, the gate variants against full
compute under the same noise) and the gate study (paired variants, what ends the skip runs)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from disk_client.protocol import BRANCHES, DiskConfig

from ..world import stacked_context
from . import stats
from .loops import deviation, summarize_deviation
from .plan import GATE_VARIANTS, EvalConfig, Spec, disk_label, gate_label
from .running import Run, Runner, decision_counts, forced_by


def pareto(cfg: EvalConfig, run: Runner, model, scenes, specs: Sequence[Spec], ref: Run) -> dict:
    t = model.context_frames
    frames, poses = stacked_context(scenes, t - 1, t)
    seeds = [sc.seed for sc in scenes]
    p, rs = cfg.pareto_steps, cfg.resamples
    rows = {}
    units = {}
    done: dict = {}
    for sp in specs:
        key = sp.config.model_dump_json()
        if key in done:  # the same configuration under two labels (e.g. the paper's gate point)
            r = done[key]
        else:
            r = run.rollout(frames, poses, seeds, sp.config, p, sp.label)
            done[key] = r
        dev = deviation(r, ref, p)
        row = {
            "family": sp.family,
            "config": sp.config.trace_config(),
            "evals": {b: stats.mean_ci(r.evals[b].mean(1), resamples=rs).as_dict() for b in BRANCHES},
            "evals_first_step": {b: float(r.evals[b][:, 0].mean()) for b in BRANCHES},
            **summarize_deviation(dev, rs),
            "first_step_psnr_db": stats.psnr_of_mse(dev["mse"][:, 0]),
        }
        if sp.config.policy == "disk":
            row["decisions"] = {b: decision_counts(r.records, b) for b in BRANCHES}
            row["forced_by"] = forced_by(r.records)
        rows[sp.label] = row
        units[sp.label] = {
            "mse": dev["mse"].mean(1),
            "traj_l2": dev["traj_l2"].mean(1),
            "evals_vision": r.evals["vision"].mean(1),
            "evals_trajectory": r.evals["trajectory"].mean(1),
            "mse_first": dev["mse"][:, 0],
        }
    labels = [lab for lab in rows if rows[lab]["family"] != "ablation"]
    front_v = stats.pareto_front(
        [rows[lab]["evals"]["vision"]["value"] for lab in labels], [rows[lab]["psnr_db"]["value"] for lab in labels]
    )
    front_t = stats.pareto_front(
        [rows[lab]["evals"]["trajectory"]["value"] for lab in labels],
        [rows[lab]["traj_l2_m"]["value"] for lab in labels],
        higher_is_better=False,
    )
    for lab, fv, ft in zip(labels, front_v, front_t):
        rows[lab]["front_vision"], rows[lab]["front_trajectory"] = fv, ft
    return {
        "steps": p,
        "rows": rows,
        "units": {lab: {key: v.tolist() for key, v in u.items()} for lab, u in units.items()},
    }


def gate_analysis(cfg: EvalConfig, par: dict) -> dict:
    """The gate variants against the paper's gate (paired over scenes, same noise), the equal-cost
    comparison against gate none's theta sweep, and which rule ends the skip runs."""
    d = DiskConfig()
    rows, units, rs = par["rows"], par["units"], cfg.resamples
    out: dict = {"reuse": {}}
    for reuse in ("hold", "linear"):
        paper = disk_label(d.theta, d.max_skips, reuse)
        if paper not in rows:
            continue
        pu = {key: np.asarray(v) for key, v in units[paper].items()}
        cmp = {}
        for gate in GATE_VARIANTS:
            lab = gate_label(gate, d.theta, d.max_skips, reuse)
            u = {key: np.asarray(v) for key, v in units[lab].items()}
            cmp[gate] = {
                "label": lab,
                "psnr_diff_db": stats.psnr_diff_ci(u["mse"], pu["mse"], resamples=rs).as_dict(),
                "first_step_psnr_diff_db": stats.psnr_diff_ci(u["mse_first"], pu["mse_first"], resamples=rs).as_dict(),
                "vision_evals_diff": stats.paired_diff_ci(
                    u["evals_vision"], pu["evals_vision"], resamples=rs
                ).as_dict(),
                "traj_l2_diff_m": stats.paired_diff_ci(u["traj_l2"], pu["traj_l2"], resamples=rs).as_dict(),
            }
        out["reuse"][reuse] = {
            "paper": paper,
            "variants": cmp,
            "decisions": rows[paper]["decisions"],
            "forced_by": rows[paper]["forced_by"],
        }
    # equal cost: gate none's (theta) curve at the paper gate's VisDiT evaluations (hold)
    curve = []
    for th in cfg.thetas:
        lab = gate_label("none", th, d.max_skips, "hold")
        if lab in rows:
            curve.append((rows[lab]["evals"]["vision"]["value"], rows[lab]["psnr_db"]["value"], lab))
    paper = disk_label(d.theta, d.max_skips, "hold")
    if len(curve) >= 2 and paper in rows:
        curve.sort()
        x = rows[paper]["evals"]["vision"]["value"]
        xs, ys = [c[0] for c in curve], [c[1] for c in curve]
        inside = xs[0] <= x <= xs[-1]
        near = min(curve, key=lambda c: abs(c[0] - x))[2]
        out["equal_cost"] = {
            "paper_evals_vision": x,
            "paper_psnr_db": rows[paper]["psnr_db"]["value"],
            "none_curve": [{"label": c[2], "evals_vision": c[0], "psnr_db": c[1]} for c in curve],
            "none_psnr_at_paper_cost_db": float(np.interp(x, xs, ys)) if inside else None,
            # the nearest-cost point of gate none's sweep, paired against the paper's gate
            "nearest": near,
            "nearest_psnr_diff_db": stats.psnr_diff_ci(units[paper]["mse"], units[near]["mse"], resamples=rs).as_dict(),
            "nearest_evals_diff": stats.paired_diff_ci(
                units[paper]["evals_vision"], units[near]["evals_vision"], resamples=rs
            ).as_dict(),
        }
    return out
