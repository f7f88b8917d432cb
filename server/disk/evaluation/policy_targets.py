"""The targets of ``disk eval-policies``: (a) far closer to full compute than DISK at its cost, (b) no worse
than DISK at a third of its cost, (c) the best adaptive policy against the best fixed schedule at equal
cost, (d) the wall speedup against the evaluation reduction."""

from __future__ import annotations

import math
from typing import Any

from disk_client.protocol import ADAPTIVE_POLICIES, BRANCHES

from . import stats
from .policy_plan import (
    BASELINE,
    EQUAL_COST_SHARE,
    TARGET_A_GAIN_DB,
    TARGET_A_L2_RATIO,
    TARGET_A_SLACK,
    TARGET_B_L2_RATIO,
    TARGET_B_SHARE,
    TARGET_D_SHARE,
    PolicyEvalConfig,
    third_budget,
)
from .policy_runs import compared

FIXED_SCHEDULES = ("fixed", "uniform")


def _v(d: dict | None, key: str = "value") -> float:
    return math.nan if d is None else float(d[key])


def _l2_within(row: dict, limit: float, key: str = "value") -> bool:
    r = row["traj_l2_ratio_vs_disk"]
    if r is None:  # DISK itself was exact on the trajectory: only an exact one is within any ratio
        return row["traj_l2_m"]["value"] == 0.0
    return float(r[key]) <= limit


def _pick(rows: dict, labels: list[str], met) -> str | None:
    """The candidate that meets the target, else the one closest (by its PSNR difference to DISK)."""
    if not labels:
        return None
    return max(labels, key=lambda a: (met(rows[a]), _v(rows[a]["psnr_diff_vs_disk_db"])))


def _summary(row: dict | None, label: str | None) -> dict:
    if row is None:
        return {"best": None}
    return {
        "best": label,
        "evals": {b: row["evals"][b]["value"] for b in BRANCHES},
        "psnr_diff_vs_disk_db": row["psnr_diff_vs_disk_db"],
        "traj_l2_ratio_vs_disk": row["traj_l2_ratio_vs_disk"],
    }


def targets(cfg: PolicyEvalConfig, comp: dict) -> dict:
    rows, unit, rs = comp["rows"], comp["units"], cfg.resamples
    disk = rows[BASELINE]
    disk_evals = {b: disk["evals"][b]["value"] for b in BRANCHES}
    others = [a for a in compared(rows) if a != BASELINE]
    out: dict = {}

    def met_a(r: dict, edge: bool = False) -> bool:
        g = r["psnr_diff_vs_disk_db"]
        if edge:
            return g["lo"] >= TARGET_A_GAIN_DB and _l2_within(r, TARGET_A_L2_RATIO, "hi")
        return g["value"] >= TARGET_A_GAIN_DB and g["lo"] > 0 and _l2_within(r, TARGET_A_L2_RATIO)

    cand = [a for a in others if all(rows[a]["evals"][b]["value"] <= disk_evals[b] + TARGET_A_SLACK for b in BRANCHES)]
    best = _pick(rows, cand, met_a)
    out["a"] = {
        "target": f"at <= DISK's evaluations + {TARGET_A_SLACK:g} per branch: frame PSNR - DISK's >= +{TARGET_A_GAIN_DB:g} dB "
        f"with the CI's lower bound > 0, and trajectory L2 <= {TARGET_A_L2_RATIO:g} x DISK's",
        "candidates": cand,
        **_summary(rows.get(best) if best else None, best),
        "met": bool(best and met_a(rows[best])),
        "met_with_ci": bool(best and met_a(rows[best], edge=True)),
    }

    def met_b(r: dict, edge: bool = False) -> bool:
        return r["psnr_diff_vs_disk_db"]["lo"] >= 0 and _l2_within(r, TARGET_B_L2_RATIO, "hi" if edge else "value")

    cand = [a for a in others if all(rows[a]["evals"][b]["value"] <= disk_evals[b] * TARGET_B_SHARE for b in BRANCHES)]
    best = _pick(rows, cand, met_b)
    out["b"] = {
        "target": "at <= a third of DISK's evaluations per branch: frame PSNR no worse than DISK's (the paired CI's lower "
        f"bound >= 0) and trajectory L2 <= {TARGET_B_L2_RATIO:g} x DISK's",
        "budget": third_budget(disk_evals),
        "candidates": cand,
        **_summary(rows.get(best) if best else None, best),
        "met": bool(best and met_b(rows[best])),
        "met_with_ci": bool(best and met_b(rows[best], edge=True)),
    }
    out["c"] = adaptive_vs_fixed(rows, unit, others, rs)
    share = {a: rows[a]["speedup_share"] for a in compared(rows)}
    ok = {a: all(v[b] >= TARGET_D_SHARE for b in BRANCHES) for a, v in share.items()}
    out["d"] = {
        "target": f"wall speedup per branch >= {TARGET_D_SHARE:g} x the evaluation reduction (reference / policy "
        "evaluations), every setting",
        "share": share,
        "met_by": [a for a, v in ok.items() if v],
        "not_met_by": [a for a, v in ok.items() if not v],
        "met": bool(ok) and all(ok.values()),
        "met_with_ci": None,  # timings are one measurement per setting: no interval
    }
    return out


def adaptive_vs_fixed(rows: dict, unit: dict, labels: list[str], rs: int) -> dict:
    """(c): every adaptive setting against the fixed schedule of the nearest total evaluations, paired;
    the best adaptive one is the one with the largest PSNR difference over its partner."""
    adaptive = [a for a in labels if rows[a]["family"] in ADAPTIVE_POLICIES]
    fixed = [a for a in labels if rows[a]["family"] in FIXED_SCHEDULES]
    base = {
        "target": "best adaptive policy (teacache, magcache, first_block, error_control) against the best fixed "
        "schedule (fixed, uniform) at equal cost (nearest evaluations over both branches), paired",
        "pairs": {},
    }
    if not adaptive or not fixed:
        note = "no available adaptive policy" if not adaptive else "no available fixed schedule"
        return {**base, "best": None, "winner": None, "met": False, "met_with_ci": False, "note": note}
    cost = {a: sum(rows[a]["evals"][b]["value"] for b in BRANCHES) for a in adaptive + fixed}
    pairs: dict[str, dict[str, Any]] = {}
    for a in adaptive:
        f = min(fixed, key=lambda x: (abs(cost[x] - cost[a]), -rows[x]["psnr_db"]["value"]))
        ua, uf = unit[a], unit[f]
        pairs[a] = {
            "fixed": f,
            "evals_diff": cost[a] - cost[f],
            "equal_cost": abs(cost[a] - cost[f]) <= EQUAL_COST_SHARE * max(cost[a], cost[f]),
            "psnr_diff_db": stats.psnr_diff_ci(ua["mse"], uf["mse"], resamples=rs).as_dict(),
            "traj_l2_diff_m": stats.paired_diff_ci(ua["traj_l2"], uf["traj_l2"], resamples=rs).as_dict(),
        }
    # the best adaptive setting among those with a fixed schedule at equal cost (else among all pairs)
    equal = [a for a in pairs if pairs[a]["equal_cost"]]
    best = max(equal or list(pairs), key=lambda a: pairs[a]["psnr_diff_db"]["value"])
    d: dict = pairs[best]["psnr_diff_db"]
    winner = "adaptive" if d["lo"] > 0 else "fixed" if d["hi"] < 0 else "neither (the CI holds 0)"
    return {
        **base,
        "pairs": pairs,
        "best": best,
        **pairs[best],
        "winner": winner,
        "met": d["value"] > 0,
        "met_with_ci": winner == "adaptive",
        "note": None
        if equal
        else f"no fixed schedule within {EQUAL_COST_SHARE:.0%} of any adaptive setting's "
        "evaluations: the nearest is used",
    }
