"""Rendering an evaluation report: the BENCHMARKS.md section (targets, front, gate study) and the
speed-quality figure."""

from __future__ import annotations

import math
from pathlib import Path

from disk_client.protocol import DiskConfig

from . import stats
from .plan import SECTION, TARGET_SCORES, EvalConfig, disk_label, gate_label
from .running import CA_DAMPING

# -- reporting ---------------------------------------------------------------------------------
COLOURS = {"uniform": "#1f77b4", "disk": "#d62728", "ancestor": "#2ca02c", "gate": "#9467bd", "ablation": "#7f7f7f"}


def figure(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["pareto"]["rows"]
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2), dpi=110)
    k = report["settings"]["diffusion_steps"]
    _front_panel(axes[0], rows, k, "vision", "psnr_db", "frame PSNR against full compute [dB] (higher is closer)")
    _front_panel(
        axes[1], rows, k, "trajectory", "traj_l2_m", "trajectory L2 against full compute [m] (lower is closer)"
    )
    for fam, c in COLOURS.items():
        axes[0].plot([], [], "o", color=c, label=fam)
    axes[0].plot([], [], "s", mfc="none", color="k", label="reuse linear (open)")
    axes[0].legend(fontsize=7)
    _per_step_panel(axes[2], rows)
    fig.suptitle(
        f"Deviation from full compute, same noise: {len(report['scenes'])} validation scenes x "
        f"{report['pareto']['steps']} closed-loop rollout steps (bars: 95% bootstrap CI); dashed: the front",
        fontsize=9,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _front_panel(ax, rows: dict, k: int, branch: str, key: str, ylabel: str) -> None:
    """One branch's panel: every setting but the ablations (open: reuse linear), its front dashed."""
    front = f"front_{branch}"
    for lab, r in rows.items():
        if r["family"] == "ablation":
            continue
        x, y = r["evals"][branch]["value"], r[key]["value"]
        linear = r["config"]["reuse"] == "linear"
        ax.errorbar(
            [x],
            [y],
            yerr=[[max(0, y - r[key]["lo"])], [max(0, r[key]["hi"] - y)]],
            fmt="s" if linear else "o",
            mfc="none" if linear else COLOURS[r["family"]],
            color=COLOURS[r["family"]],
            ms=5,
            lw=0.8,
            capsize=2,
        )
        if r.get(front):
            ax.annotate(
                lab.replace("disk ", "").replace(", ", "\n"),
                (x, y),
                fontsize=5,
                xytext=(3, 3),
                textcoords="offset points",
            )
    pts = sorted((r["evals"][branch]["value"], r[key]["value"]) for r in rows.values() if r.get(front))
    if pts:
        ax.plot(*zip(*pts), "k--", lw=0.8, alpha=0.6)
    ax.set_xlabel(f"{'VisDiT' if branch == 'vision' else 'TrajDiT'} evaluations per rollout step (K = {k})")
    ax.set_ylabel(ylabel, fontsize=8)
    ax.grid(alpha=0.3)


def _per_step_panel(ax, rows: dict) -> None:
    """Frame PSNR per rollout step of DISK's defaults and its ancestor (hold and linear), two uniform settings."""
    d = DiskConfig()
    picks = [
        disk_label(d.theta, d.max_skips, "hold"),
        gate_label("none", d.theta, d.max_skips, "hold"),
        disk_label(d.theta, d.max_skips, "linear"),
        gate_label("none", d.theta, d.max_skips, "linear"),
    ]
    picks += [lab for lab in rows if rows[lab]["family"] == "uniform" and lab.endswith("hold")][:2]
    for lab in picks:
        if lab in rows:
            y = rows[lab]["psnr_db_per_step"]
            ax.plot(range(len(y)), y, "-o", ms=3, label=lab.replace("disk ", ""))
    ax.set_xlabel("rollout step")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("frame PSNR against full compute [dB]", fontsize=8)
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)


def result_command(command: str) -> str:
    """The command without the flags that only say where the outputs go."""
    words, out, skip = command.split(), [], False
    for w in words:
        if skip:
            skip = False
            continue
        if w.split("=")[0] in ("--json", "--out", "--figure", "--render"):
            skip = "=" not in w
            continue
        out.append(w)
    return " ".join(out)


def _e(d: dict, nd: int = 2) -> str:
    return stats.Estimate(d["value"], d["lo"], d["hi"]).fmt(nd)


def _num(x: float, nd: int = 2) -> str:
    return "inf" if x == math.inf else f"{x:.{nd}f}"


def _yes(b: bool) -> str:
    return "**yes**" if b else "**no**"


def render(report: dict, cfg: EvalConfig) -> str:
    lines = [f"<!-- bench:{SECTION}:start -->", *_head(report, cfg), *_targets(report), *_closed_loop(report)]
    lines += _pareto(report)
    lines += front_statements(report["pareto"])
    if cfg.figure:
        lines += ["", f"![Pareto comparison]({cfg.figure})"]
    lines += gate_section(report, cfg)
    lines += ["", f"<!-- bench:{SECTION}:end -->", ""]
    return "\n".join(lines)


def _head(report: dict, cfg: EvalConfig) -> list[str]:
    """The heading and what the run was: command, model, machine, running time, what the figures are."""
    weights = "random weights" if report["random_weights"] else report["weights"]
    m = report["machine"]
    ol = report["open_loop"]
    n_sc = len(report["scenes"])
    return [
        "## Evaluation on held-out scenes (`make eval`)",
        "",
        f"- command: `{result_command(cfg.command)}`; model {report['model']} ({weights}); K = {cfg.diffusion_steps}; "
        f"validation scenes {report['scenes'][0]} .. {report['scenes'][-1]} ({n_sc}); open loop {ol['windows']} "
        "windows; every policy with the same noise",
        f"- machine: {m['cpus']}-core CPU ({m['processor']}), {m['torch_threads']} torch thread(s), torch {m['torch']}, "
        f"device {cfg.device}; running time {report['seconds'] / 60:.1f} min (estimated beforehand: "
        f"{report['estimate_s'] / 60:.1f} min at the load then, "
        f"{report.get('estimate_idle_s', report['estimate_s']) / 60:.1f} min on an idle machine)",
        "- every figure: value [95% percentile bootstrap CI over scenes or windows, "
        f"{cfg.resamples} resamples]; differences between policies are paired (same scenes, same noise)",
        *(
            [
                f"- a reduced run: {n_sc} scenes and {ol['windows']} open-loop windows, fewer than the full evaluation's "
                "16 and 64 (`make eval`): its intervals are wider, and what they do not separate is not resolved here",
                "",
            ]
            if n_sc < 16 or ol["windows"] < 64
            else [""]
        ),
    ]


def _targets(report: dict) -> list[str]:
    """The targets table, the stronger kinematic baseline and how many targets are met."""
    ol, cl = report["open_loop"], report["closed_loop"]
    lines = [
        "### Targets (issue 10, item 2), each with its baseline",
        "",
        "| target | model | baseline | model - baseline (paired) | model / baseline | target | met | met at the CI's edge |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, t in list(ol["targets"].items()) + list(cl["targets"].items()):
        nd = 3 if name in TARGET_SCORES or name == "patch seams" else 2
        diff = _e(t["diff"], nd) if "diff" in t else "-"
        ratio = _e(t["ratio"], 2) if "ratio" in t else "-"
        lines.append(
            f"| {name} | {_e(t['value'], nd)} | {_e(t['baseline'], nd)} ({t['baseline_name']}) | {diff} | {ratio} | "
            f"{t['target']} | {_yes(t['met'])} | {_yes(t['met_with_ci'])} |"
        )
    met = sum(t["met"] for t in list(ol["targets"].values()) + list(cl["targets"].values()))
    total = len(ol["targets"]) + len(cl["targets"])
    ca = ol.get("constant_acceleration")
    if ca:
        lines += [
            "",
            "A stronger kinematic baseline, not a target: damped constant acceleration (the last change of the "
            f"forward motion and yaw rate kept, damped {CA_DAMPING:g} per frame). Its L2 "
            + ", ".join(f"at {hz} {_e(v['value'])} m" for hz, v in ca.items())
            + "; the model over it "
            + ", ".join(f"{_e(v['ratio'])} at {hz}" for hz, v in ca.items())
            + ".",
        ]
    return lines + [
        "",
        f"{met} of {total} targets met (point estimates). Open loop: one rollout step, policy `none`, from the true "
        f"context at frames {ol['indices']} of each scene; PSNR in dB, L2 in m. Closed loop: {cl['steps']} rollout steps "
        f"under `none`; the PDMS-like terms are means over scenes (no-collision and comfort are 0/1 per scene); the seam ratio "
        f"is the mean pixel step across the codec's {cl['patch']} x {cl['patch']} patch boundaries over the step elsewhere "
        "(about 1 where no grid shows).",
    ]


def _closed_loop(report: dict) -> list[str]:
    """The closed-loop table (none, DISK and the baselines) and DISK's deviation from full compute."""
    ol, cl = report["open_loop"], report["closed_loop"]
    lines = [
        "",
        f"### Closed loop, {cl['steps']} rollout steps",
        "",
        "| policy | TrajDiT evals | VisDiT evals | path L2 [m] | frame PSNR vs world [dB] | PDMS-like | NC | DAC | EP | comfort |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in cl["rows"].items():
        sc = r["scores"]
        ev = r.get("evals")
        lines.append(
            f"| {label} | {_e(ev['trajectory'], 1) if ev else '-'} | {_e(ev['vision'], 1) if ev else '-'} | {_e(r['path_l2_m'])} | "
            f"{_e(r['frame_psnr_db']) if 'frame_psnr_db' in r else '-'} | {_e(sc['pdms'])} | {_e(sc['no_collision'])} | "
            f"{_e(sc['drivable_area'])} | {_e(sc['progress'])} | {_e(sc['comfort'])} |"
        )
    dd = cl["rows"]["disk"]["deviation"]
    return lines + [
        "",
        f"DISK (defaults) against full compute over the {cl['steps']} steps, same noise: frame PSNR {_e(dd['psnr_db'])} dB, "
        f"trajectory L2 {_e(dd['traj_l2_m'], 3)} m; open loop, one step: frame PSNR difference to `none` "
        f"{_e(ol['disk_vs_none']['frame_psnr_diff_db'])} dB.",
    ]


def _pareto(report: dict) -> list[str]:
    """The Pareto table (every setting's deviation from full compute) and the two fronts."""
    par = report["pareto"]
    n_sc = len(report["scenes"])
    lines = [
        "",
        f"### Pareto comparison: deviation from full compute ({n_sc} scenes x {par['steps']} closed-loop rollout steps, same noise)",
        "",
        "Frame PSNR and trajectory L2 (mean over the 15 poses) of every rollout step against `none`'s under the same noise, "
        "pooled over steps; evaluations per branch and rollout step. *front*: on the computed Pareto front of its branch "
        "(fewest evaluations for its fidelity) among all rows but the ablations.",
        "",
        "| setting | VisDiT evals | frame PSNR [dB] | front (vision) | TrajDiT evals | trajectory L2 [m] | front (trajectory) | PSNR, first step [dB] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in par["rows"].items():
        lines.append(
            f"| {label} | {_e(r['evals']['vision'], 1)} | {_e(r['psnr_db'])} | {'front' if r.get('front_vision') else ''} | "
            f"{_e(r['evals']['trajectory'], 1)} | {_e(r['traj_l2_m'], 3)} | {'front' if r.get('front_trajectory') else ''} | "
            f"{_num(r['first_step_psnr_db'])} |"
        )
    fv = [lab for lab, r in par["rows"].items() if r.get("front_vision")]
    ft = [lab for lab, r in par["rows"].items() if r.get("front_trajectory")]
    return lines + [
        "",
        f"On the vision front: {', '.join(fv) or 'none'}.",
        "",
        f"On the trajectory front: {', '.join(ft) or 'none'}.",
    ]


def front_statements(par: dict) -> list[str]:
    """Plain comparisons at (nearly) equal cost: each DISK setting against the uniform setting of
    the same reuse whose VisDiT cost is closest."""
    rows = par["rows"]
    out = []
    for reuse in ("hold", "linear"):
        uni = [
            (r["evals"]["vision"]["value"], lab)
            for lab, r in rows.items()
            if r["family"] == "uniform" and r["config"]["reuse"] == reuse
        ]
        dsk = [
            (r["evals"]["vision"]["value"], lab)
            for lab, r in rows.items()
            if r["family"] == "disk" and r["config"]["reuse"] == reuse
        ]
        if not uni or not dsk:
            continue
        better = sum(
            1
            for x, lab in dsk
            if any(
                rows[u]["evals"]["vision"]["value"] <= x
                and rows[u]["psnr_db"]["value"] >= rows[lab]["psnr_db"]["value"]
                for _, u in uni
            )
        )
        out.append(
            f"- reuse {reuse}: {better} of {len(dsk)} DISK settings are matched or beaten in frame PSNR by a `uniform` "
            f"setting that costs no more VisDiT evaluations"
            + (" (against the paper, which finds fixed-step schedules degrade fidelity)." if better else ".")
        )
        d = DiskConfig()
        lab = disk_label(d.theta, d.max_skips, reuse)
        if lab in rows:
            x = rows[lab]["evals"]["vision"]["value"]
            near = min(uni, key=lambda t: abs(t[0] - x))[1]
            du, uu = par["units"][lab], par["units"][near]
            dp = stats.psnr_diff_ci(du["mse"], uu["mse"])
            de = stats.paired_diff_ci(du["evals_vision"], uu["evals_vision"])
            out.append(
                f"  DISK's defaults ({lab}) against the nearest-cost `{near}`: frame PSNR {dp.fmt(2)} dB "
                f"({'closer to full compute' if dp.value > 0 else 'further from full compute'}"
                f"{'' if dp.excludes(0) else ', not significant'}) at {de.fmt(1)} VisDiT evaluations per step"
                + (" (against the paper)." if dp.value < 0 and dp.excludes(0) else ".")
            )
            anc = f"ancestor (gate none, no seeding), {reuse}"
            if anc in rows:
                au = par["units"][anc]
                ap = stats.psnr_diff_ci(du["mse"], au["mse"])
                ae = stats.paired_diff_ci(du["evals_vision"], au["evals_vision"])
                worse = ap.hi < 0 and ae.value >= 0
                out.append(
                    f"  DISK's defaults against the single-branch ancestor (gate none, no seeding), {reuse}: frame PSNR "
                    f"{ap.fmt(2)} dB at {ae.fmt(1)} VisDiT evaluations per step"
                    + (
                        ": the ancestor is closer to full compute for no more cost (against the paper)."
                        if worse
                        else "."
                    )
                )
    return ["", *out] if out else []


def gate_section(report: dict, cfg: EvalConfig) -> list[str]:
    gate = report["gate"]
    d = DiskConfig()
    lines = [
        "",
        f"### The gate, examined (theta = {d.theta:g}, C_max = {d.max_skips}, seeding on)",
        "",
        "Each gate against the paper's (`trajectory_to_vision`: the trajectory's sigma forces vision compute), paired over "
        "scenes with the same noise. The variants forward only some parts of the trajectory's sigma: "
        "`trajectory_to_vision_warmup_stall` (warm-up and stall flags), `trajectory_to_vision_cap` (the cap only); `none` forwards nothing.",
        "",
        "| reuse | gate | frame PSNR - paper's [dB] | first step only [dB] | VisDiT evals - paper's | trajectory L2 - paper's [m] |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = []
    for reuse, g in gate["reuse"].items():
        for name, c in g["variants"].items():
            lines.append(
                f"| {reuse} | {name} | {_e(c['psnr_diff_db'])} | {_e(c['first_step_psnr_diff_db'])} | "
                f"{_e(c['vision_evals_diff'], 1)} | {_e(c['traj_l2_diff_m'], 3)} |"
            )
            verdicts.append(gate_verdict(reuse, name, c))
    lines += ["", *verdicts]
    for reuse, g in gate["reuse"].items():
        f = g.get("forced_by")
        if f is None:
            continue
        lines.append(
            f"- {reuse}: the paper's gate forced {f['forced']} vision computes that vision would have skipped; the "
            f"trajectory flag behind them: warm-up {f['warmup']}, C_max cap {f['cap']}, stall {f['stall']} (both branches "
            "share the seeded warm-up W_s, so a forwarded warm-up flag never forces anything)."
        )
    eq = gate.get("equal_cost")
    if eq:
        lines += _equal_cost(eq)
    return lines + _skip_run_ends(gate, d.max_skips)


def _equal_cost(eq: dict) -> list[str]:
    """The paper's gate against gate ``none`` at equal cost (interpolated over its theta sweep) and at the nearest."""
    if eq["none_psnr_at_paper_cost_db"] is not None:
        diff = eq["paper_psnr_db"] - eq["none_psnr_at_paper_cost_db"]
        lines = [
            "",
            f"- Equal cost (hold): the paper's gate reaches {eq['paper_psnr_db']:.2f} dB at {eq['paper_evals_vision']:.1f} VisDiT "
            f"evaluations; gate `none`, its theta swept, reaches {eq['none_psnr_at_paper_cost_db']:.2f} dB at that cost "
            f"(interpolated): the gate {'gains' if diff > 0 else 'loses'} {abs(diff):.2f} dB at equal cost"
            f"{' (against the paper)' if diff <= 0 else ''}.",
        ]
    else:
        lines = [
            "",
            f"- Equal cost (hold): the paper's gate's cost ({eq['paper_evals_vision']:.1f} VisDiT evaluations) lies outside "
            "gate `none`'s theta sweep; no interpolation.",
        ]
    if "nearest" in eq:
        dp, de = eq["nearest_psnr_diff_db"], eq["nearest_evals_diff"]
        against = dp["hi"] < 0 or (not (dp["lo"] > 0) and de["lo"] > 0)
        lines.append(
            f"- Nearest cost (hold): the paper's gate against `{eq['nearest']}`, paired: frame PSNR {_e(dp)} dB at "
            f"{_e(de, 1)} VisDiT evaluations per step: the paper's gate is "
            + (
                "closer to full compute"
                if dp["lo"] > 0
                else "further from full compute"
                if dp["hi"] < 0
                else "not distinguishably closer"
            )
            + (" (against the paper)." if against else ".")
        )
    return lines


def _skip_run_ends(gate: dict, cmax: int) -> list[str]:
    """Which rule ends the skip runs, per reuse rule and branch, and what the cap's share means."""
    lines = [
        "",
        "#### Which rule ends the skip runs",
        "",
        "| reuse | branch | skips (all decided by the test) | runs of skips | ended by the cap | ended by the test | by the gate | by a stall | open at step K | test would have skipped again at the cap | test passes when consulted |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    notes = []
    for reuse, g in gate["reuse"].items():
        for b, c in g["decisions"].items():
            ended = max(1, c["ended_by_cap"] + c["ended_by_test"] + c["ended_by_gate"] + c["ended_by_stall"])
            lines.append(
                f"| {reuse} | {b} | {c['skips']} | {c['runs']} | {c['ended_by_cap']} ({100 * c['ended_by_cap'] / ended:.0f}%) | "
                f"{c['ended_by_test']} ({100 * c['ended_by_test'] / ended:.0f}%) | {c['ended_by_gate']} | {c['ended_by_stall']} | "
                f"{c['open_at_end']} | {100 * c['cap_while_test_passes'] / max(1, c['ended_by_cap']):.0f}% | "
                f"{100 * c['test_passed'] / max(1, c['test_consulted']):.0f}% |"
            )
            others = {
                "test": c["ended_by_test"] / ended,
                "gate": c["ended_by_gate"] / ended,
                "stall": c["ended_by_stall"] / ended,
            }
            notes.append(
                (reuse, b, c["ended_by_cap"] / ended, c["cap_while_test_passes"] / max(1, c["ended_by_cap"]), others)
            )
    return lines + ["", *cap_meaning(notes, cmax)]


def gate_verdict(reuse: str, name: str, c: dict) -> str:
    p, e = c["psnr_diff_db"], c["vision_evals_diff"]
    sig = p["lo"] > 0 or p["hi"] < 0
    closer = p["value"] > 0
    cheaper = e["value"] < 0
    if sig and closer and e["value"] <= 0:
        verdict = (
            f"better than the paper's gate: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] closer to full compute "
            f"with {-e['value']:.1f} fewer VisDiT evaluations per step (against the paper)"
        )
    elif sig and not closer and e["value"] >= 0:
        verdict = f"worse than the paper's gate: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] at {e['value']:+.1f} VisDiT evaluations per step"
    elif not sig:
        verdict = (
            f"not distinguishable from the paper's gate in frame PSNR ({p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}]) "
            f"at {e['value']:+.1f} VisDiT evaluations per step"
            + (" (cheaper with no measurable loss: against the paper)" if cheaper and e["hi"] < 0 else "")
        )
    else:
        verdict = (
            f"a trade: {p['value']:+.2f} dB [{p['lo']:+.2f}, {p['hi']:+.2f}] for {e['value']:+.1f} VisDiT evaluations per step; "
            "see the equal-cost line"
        )
    return f"- {reuse}, gate `{name}`: {verdict}."


def cap_meaning(notes, cmax: int) -> list[str]:
    out = []
    for reuse, b, cap_share, passes, others in notes:
        if cap_share >= 0.8 and passes >= 0.8:
            out.append(
                f"- {reuse}, {b}: the cap ends {100 * cap_share:.0f}% of the skip runs and the test would have skipped on in "
                f"{100 * passes:.0f}% of them: the second-order test passes almost by construction, so after the warm-up the "
                f"branch computes about every {cmax + 1}th step; DISK's schedule is then set by C_max (nearly a uniform grid), not by the test."
            )
        else:
            rest = ", ".join(f"the {k} {100 * v:.0f}%" for k, v in others.items())
            out.append(
                f"- {reuse}, {b}: the cap ends {100 * cap_share:.0f}% of the skip runs (the test would have skipped on in "
                f"{100 * passes:.0f}% of those); {rest}."
            )
    return out
