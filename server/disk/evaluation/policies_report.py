"""Rendering a ``disk eval-policies`` report: the BENCHMARKS.md section (per setting, K scaling,
targets) and the two-panel Pareto figure. Every number comes from the report."""

from __future__ import annotations

from pathlib import Path

from disk_client.protocol import BRANCHES

from .policy_plan import BASELINE, REFERENCE, SECTION, PolicyEvalConfig
from .policy_runs import PSNR_CAP_DB
from .report import _e, _yes, result_command

# one marker (and colour) per family; a family not named here gets the last one
MARKERS = {
    "disk": ("o", "#d62728"),
    "uniform": ("s", "#1f77b4"),
    "fixed": ("^", "#2ca02c"),
    "teacache": ("v", "#9467bd"),
    "magcache": ("D", "#8c564b"),
    "first_block": ("P", "#e377c2"),
    "error_control": ("*", "#ff7f0e"),
    "other": ("x", "#7f7f7f"),
}
SHORT = {"trajectory": "T", "vision": "V"}


def figure(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    comp = report["comparison"]
    rows = {a: r for a, r in comp["rows"].items() if r["status"] == "ok" and r["family"] != "reference"}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), dpi=110)
    panels = (
        (axes[0], "vision", "psnr_db", "front_vision", "frame PSNR against full compute [dB] (higher is closer)"),
        (
            axes[1],
            "trajectory",
            "traj_l2_m",
            "front_trajectory",
            "trajectory L2 against full compute [m] (lower is closer)",
        ),
    )
    seen = set()
    for ax, branch, key, front, ylabel in panels:
        for lab, r in rows.items():
            marker, colour = MARKERS.get(r["family"], MARKERS["other"])
            x, y = r["evals"][branch]["value"], r[key]["value"]
            ax.errorbar(
                [x],
                [y],
                yerr=[[max(0, y - r[key]["lo"])], [max(0, r[key]["hi"] - y)]],
                fmt=marker,
                color=colour,
                ms=6,
                lw=0.8,
                capsize=2,
                label=r["family"] if r["family"] not in seen else None,
            )
            seen.add(r["family"])
            if r.get(front):
                ax.annotate(lab, (x, y), fontsize=5, xytext=(3, 3), textcoords="offset points")
        pts = sorted((r["evals"][branch]["value"], r[key]["value"]) for r in rows.values() if r.get(front))
        if pts:
            ax.plot(*zip(*pts), "k--", lw=0.8, alpha=0.6)
        ax.set_xlabel(
            f"{'VisDiT' if branch == 'vision' else 'TrajDiT'} evaluations per rollout step (K = {comp['diffusion_steps']})"
        )
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(
        f"Step policies against full compute, same noise: {len(report['scenes'])} validation scenes x {comp['steps']} "
        "closed-loop rollout steps (bars: 95% bootstrap CI; dashed: the front; full compute itself left out)",
        fontsize=9,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _psnr(r: dict) -> str:
    return "exact" if r["exact"] else _e(r["psnr_db"])


def _opt(d: dict | None, nd: int = 2) -> str:
    return "-" if d is None else _e(d, nd)


def _x(v: float) -> str:
    return f"{v:.2f}x"


def render(report: dict, cfg: PolicyEvalConfig) -> str:
    lines = [f"<!-- bench:{SECTION}:start -->", *_head(report, cfg), *_settings(report), *_fronts(report, cfg)]
    lines += _scaling(report["scaling"])
    lines += _targets(report["targets"])
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def _head(report: dict, cfg: PolicyEvalConfig) -> list[str]:
    """The heading and what the run was: command, model, machine, running time, what the figures are."""
    comp, rows = report["comparison"], report["comparison"]["rows"]
    m = report["machine"]
    weights = "random weights" if report["random_weights"] else report["weights"]
    n_sc = len(report["scenes"])
    ok = [r for r in rows.values() if r["status"] == "ok"]
    return [
        "## Step policies against full compute (`make eval-policies`)",
        "",
        f"- command: `{result_command(cfg.command)}`; model {report['model']} ({weights}); K = {comp['diffusion_steps']}; "
        f"validation scenes {report['scenes'][0]} .. {report['scenes'][-1]} ({n_sc}) x {comp['steps']} closed-loop "
        f"rollout steps; every setting with the same noise; reference: {REFERENCE}; paired baseline: {BASELINE}",
        f"- machine: {m['cpus']}-core CPU ({m['processor']}), {m['torch_threads']} torch thread(s), torch {m['torch']}, "
        f"device {cfg.device}; running time {report['seconds'] / 60:.1f} min (estimated beforehand: "
        f"{report['estimate_s'] / 60:.1f} min at the load then, {report['estimate_idle_s'] / 60:.1f} min on an idle machine)",
        f"- every figure: value [95% percentile bootstrap CI over scenes, {cfg.resamples} resamples]; differences and "
        f"ratios to {BASELINE} are paired (same scenes, same noise); frame PSNR is that of the mean frame MSE over the "
        f"rollout steps against full compute, *exact* where every frame is identical (the MSE of each step is floored "
        f"at that of {PSNR_CAP_DB:g} dB, which caps the intervals); trajectory L2 is the mean (x, y) distance of the "
        "predicted poses to full compute's; evaluations and probes per branch and rollout step",
        f"- {len(ok)} of {len(rows)} settings ran; the others are marked *unavailable* with the reason",
    ]


def _settings(report: dict) -> list[str]:
    """The table of every setting against full compute."""
    comp = report["comparison"]
    lines = [
        "",
        f"### Per setting ({len(report['scenes'])} scenes x {comp['steps']} rollout steps)",
        "",
        "Speedup: wall time of the branch under full compute over the setting's, beside the evaluation reduction "
        "(full compute's evaluations over the setting's), per branch (T: TrajDiT, V: VisDiT).",
        "",
        "| setting | family | TrajDiT evals | VisDiT evals | probes (T / V) | ms / rollout step (T / V) | "
        "speedup vs evaluation reduction | frame PSNR vs full [dB] | ΔPSNR vs DISK [dB] | traj L2 [m] | L2 / DISK's |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for lab, r in comp["rows"].items():
        if r["status"] != "ok":
            lines.append(f"| {lab} | {r['family']} | {r['status']} | | | | | | | | |")
            continue
        ms = r["ms_per_step"]
        speed = "; ".join(f"{SHORT[b]} {_x(r['speedup'][b])} vs {_x(r['eval_reduction'][b])}" for b in BRANCHES)
        diff = "-" if lab == BASELINE else _e(r["psnr_diff_vs_disk_db"])
        if r["exact"] and lab != BASELINE:
            diff = f"exact (capped: {diff})"
        ratio = "-" if lab == BASELINE else _opt(r["traj_l2_ratio_vs_disk"])
        lines.append(
            f"| {lab} | {r['family']} | {_e(r['evals']['trajectory'], 1)} | {_e(r['evals']['vision'], 1)} | "
            f"{r['probes']['trajectory']:.1f} / {r['probes']['vision']:.1f} | {ms['total']:.0f} "
            f"({ms['trajectory']:.0f} / {ms['vision']:.0f}) | {speed} | {_psnr(r)} | {diff} | "
            f"{_e(r['traj_l2_m'], 3)} | {ratio} |"
        )
    return lines


def _fronts(report: dict, cfg: PolicyEvalConfig) -> list[str]:
    """The settings on each branch's Pareto front, and the figure."""
    rows = report["comparison"]["rows"]
    fv = [a for a, r in rows.items() if r.get("front_vision")]
    ft = [a for a, r in rows.items() if r.get("front_trajectory")]
    lines = [
        "",
        f"Pareto front, vision (PSNR against VisDiT evaluations): {', '.join(fv) or 'none'}.",
        "",
        f"Pareto front, trajectory (L2 against TrajDiT evaluations): {', '.join(ft) or 'none'}.",
    ]
    if cfg.figure:
        lines += ["", f"![Step policies, Pareto fronts]({cfg.figure})"]
    return lines


def _scaling(sc: dict) -> list[str]:
    """The K-scaling table: each K's settings against full compute at that K."""
    lines = [
        "",
        f"### K scaling ({len(sc['scenes'])} scenes x {sc['steps']} rollout step(s), each against full compute at its K)",
        "",
        *(
            [
                f"At K = {sc['reused_k']} the rows are the comparison's own rollouts (its first "
                f"{len(sc['scenes'])} scenes and {sc['steps']} step(s)) where it ran the setting.",
                "",
            ]
            if sc.get("reused_k")
            else []
        ),
        "| K | setting | TrajDiT evals | VisDiT evals | evals / K (T / V) | frame PSNR vs full [dB] | traj L2 [m] |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, krows in sc["rows"].items():
        for lab, r in krows.items():
            if r["status"] != "ok":
                lines.append(f"| {k} | {lab} | {r['status']} | | | | |")
                continue
            share = r["eval_share"]
            lines.append(
                f"| {k} | {lab} | {_e(r['evals']['trajectory'], 1)} | {_e(r['evals']['vision'], 1)} | "
                f"{share['trajectory']:.3f} / {share['vision']:.3f} | {_psnr(r)} | {_e(r['traj_l2_m'], 3)} |"
            )
    return lines


def _targets(tg: dict) -> list[str]:
    """The targets table, (a) to (d)."""
    lines = [
        "",
        "### Targets",
        "",
        "*met*: the target's rule on the point estimates (with the CI clause the rule names); *at the CI's edge*: "
        "every clause at its interval's conservative end.",
        "",
        "| target | rule | setting | figures | met | met at the CI's edge |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("a", "b"):
        t = tg[name]
        if t["best"] is None:
            figs = f"no available setting at that cost ({len(t['candidates'])} candidates)"
        else:
            figs = (
                f"ΔPSNR {_e(t['psnr_diff_vs_disk_db'])} dB; L2 / DISK's {_opt(t['traj_l2_ratio_vs_disk'])}; evals "
                + " / ".join(f"{SHORT[b]} {t['evals'][b]:.1f}" for b in BRANCHES)
                + f" ({len(t['candidates'])} candidates)"
            )
        lines.append(
            f"| ({name}) | {t['target']} | {t['best'] or '-'} | {figs} | {_yes(t['met'])} | {_yes(t['met_with_ci'])} |"
        )
    c = tg["c"]
    if c["best"] is None:
        lines.append(f"| (c) | {c['target']} | - | {c['note']} | {_yes(False)} | {_yes(False)} |")
    else:
        lines.append(
            f"| (c) | {c['target']} | {c['best']} vs {c['fixed']} | ΔPSNR {_e(c['psnr_diff_db'])} dB, Δ traj L2 "
            f"{_e(c['traj_l2_diff_m'], 3)} m at {c['evals_diff']:+.1f} evaluations (both branches; "
            f"{'equal cost' if c['equal_cost'] else c['note']}): the winner is {c['winner']} | "
            f"{_yes(c['met'])} | {_yes(c['met_with_ci'])} |"
        )
    d = tg["d"]
    missed = ", ".join(d["not_met_by"]) or "none"
    lines.append(
        f"| (d) | {d['target']} | all {len(d['share'])} | met by {len(d['met_by'])} of {len(d['share'])}; not met by: "
        f"{missed} | {_yes(d['met'])} | - (one timing per setting) |"
    )
    return lines
