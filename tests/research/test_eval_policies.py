"""``disk eval-policies``: the QUICK plan end to end on the tiny model (JSON, the BENCHMARKS.md section
and the figure), full compute exact against itself, DISK's row, a setting that cannot run reported
and not crashing the run, the targets; the probe counts and the spec list without running."""

import json
import math

import numpy as np
import pytest
import torch

from disk.evaluation import policies
from disk.evaluation.policy_plan import (
    BASELINE,
    OTHER_POLICIES,
    QUICK,
    REFERENCE,
    PolicyEvalConfig,
    PolicySpec,
    disk_budget,
    policy_specs,
    third_budget_specs,
)
from disk.evaluation.policy_runs import PSNR_CAP_DB, probe_counts

BROKEN = PolicySpec("uniform N=1000000", "uniform", {"policy": "uniform", "uniform_steps": 10**6})


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policies")
    bench = tmp / "BENCHMARKS.md"
    bench.write_text("# Benchmarks\n\n<!-- bench:other:start -->\nkept\n<!-- bench:other:end -->\n")
    with pytest.MonkeyPatch.context() as mp:
        # one setting whose DiskConfig cannot validate (N > K): it must be reported, not crash the run
        mp.setattr(policies, "policy_specs", lambda cfg: [*policy_specs(cfg), BROKEN])
        args = ["--quick", "--threads", "1", "--json", str(tmp / "p.json"), "--out", str(bench)]
        assert policies.main([*args, "--figure", str(tmp / "f.png")]) == 0
    return json.loads((tmp / "p.json").read_text()), bench.read_text(), tmp


@pytest.mark.slow
def test_json_rows_reference_exact_and_disk_paired(quick):
    rep, _, _ = quick
    comp = rep["comparison"]
    assert comp["diffusion_steps"] == QUICK["diffusion_steps"] and comp["steps"] == QUICK["steps"]
    assert len(rep["scenes"]) == QUICK["scenes"] and min(rep["scenes"]) >= 1_000_000
    rows = comp["rows"]
    ref = rows[REFERENCE]
    assert ref["status"] == "ok" and ref["exact"] and ref["family"] == "reference"
    assert ref["traj_l2_m"]["value"] == 0.0 and ref["traj_l2_m"]["hi"] == 0.0
    assert ref["psnr_db"]["value"] == pytest.approx(PSNR_CAP_DB)  # capped, not infinite
    k = QUICK["diffusion_steps"]
    assert all(ref["evals"][b]["value"] == k for b in ("trajectory", "vision"))
    disk = rows[BASELINE]
    assert disk["status"] == "ok" and disk["config"]["policy"] == "disk"
    assert disk["psnr_diff_vs_disk_db"]["value"] == 0.0 and disk["traj_l2_ratio_vs_disk"]["value"] == 1.0
    assert disk["evals"]["vision"]["value"] < k
    for r in rows.values():
        assert r["status"] == "ok" or r["status"].startswith("unavailable: ")
        if r["status"] == "ok":
            e = r["psnr_diff_vs_disk_db"]
            assert e["lo"] <= e["value"] <= e["hi"]
            assert r["ms_per_step"]["total"] > 0 and set(r["speedup"]) == {"trajectory", "vision"}
            assert r["probes"]["trajectory"] >= 0
    assert rows[BROKEN.label]["status"].startswith("unavailable: ") and "uniform_steps" in rows[BROKEN.label]["status"]
    # one family per other policy the protocol names, each run or said to be unavailable
    assert {r["family"] for r in rows.values()} >= {"reference", "disk", "uniform", *OTHER_POLICIES}
    assert any(r.get("front_vision") for r in rows.values()) and any(r.get("front_trajectory") for r in rows.values())


@pytest.mark.slow
def test_scaling_and_targets(quick):
    rep, _, _ = quick
    sc = rep["scaling"]
    assert sc["ks"] == list(QUICK["scaling_ks"]) and set(sc["rows"]) == {str(k) for k in QUICK["scaling_ks"]}
    for k, rows in sc["rows"].items():
        assert rows[REFERENCE]["exact"] and rows[REFERENCE]["evals"]["vision"]["value"] == int(k)
        assert rows[BASELINE]["status"] == "ok"
    t = rep["targets"]
    assert set(t) == {"a", "b", "c", "d"}
    for name in "abcd":
        assert isinstance(t[name]["met"], bool) and t[name]["target"]
    assert t["b"]["budget"] >= 1
    assert set(t["d"]["met_by"]) | set(t["d"]["not_met_by"]) == set(t["d"]["share"])


@pytest.mark.slow
def test_markdown_section_and_figure(quick):
    rep, text, tmp = quick
    assert "kept" in text and "<!-- bench:policies:start -->" in text and "<!-- bench:policies:end -->" in text
    assert "`disk eval-policies --quick --threads 1`" in text  # the command, without the output paths
    assert "- machine: " in text and "### K scaling" in text and "### Targets" in text
    assert f"| {REFERENCE} | reference |" in text and "| exact |" in text
    assert f"| {BASELINE} | disk |" in text and f"| {BROKEN.label} | uniform | unavailable: " in text
    for name in "abcd":
        assert f"| ({name}) |" in text
    assert (tmp / "f.png").stat().st_size > 10_000
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in _floats(rep))


def _floats(o):
    if isinstance(o, dict):
        for v in o.values():
            yield from _floats(v)
    elif isinstance(o, list):
        for v in o:
            yield from _floats(v)
    elif isinstance(o, float):
        yield o


def test_probe_counts_from_records():
    class Rec:
        probes = torch.tensor([[True, False], [True, True], [False, False]])  # [K, B]

    assert probe_counts(Rec(), 2).tolist() == [2.0, 1.0]
    assert probe_counts(object(), 3).tolist() == [0.0, 0.0, 0.0]  # no probes: 0


def test_spec_list_holds_the_grid():
    cfg = PolicyEvalConfig()
    specs = policy_specs(cfg)
    labels = [s.label for s in specs]
    assert labels[:2] == [REFERENCE, BASELINE] and len(set(labels)) == len(labels)
    fam = {s.family for s in specs}
    assert {"reference", "disk", "uniform", *OTHER_POLICIES} <= fam
    budgets = sorted({s.settings["budget"] for s in specs if s.family == "fixed" and "budget" in s.settings})
    assert budgets == cfg.of_k(cfg.budget_fractions) == [10, 20, 30]
    assert {s.settings.get("reuse") for s in specs if "budget" in s.settings} == {"linear", "taylor2"}
    assert np.all([s.config(cfg.diffusion_steps).diffusion_steps == 100 for s in specs[:4]])
    # beside each searched mask, the same budget placed by the density (the request names the keeps)
    density = [s for s in specs if "density" in s.label]
    assert [s.settings["budget"] for s in density] == [10, 20, 30]
    assert all(s.settings["keep_first"] == 2 and s.settings["keep_last"] == 3 for s in density)


@pytest.mark.parametrize("args, needle", [(["--scenes", "0"], "--scenes"), (["--threads", "0"], "--threads")])
def test_bad_arguments_exit_2(capsys, args, needle):
    with pytest.raises(SystemExit) as e:
        policies.main(args)
    assert e.value.code == 2 and needle in capsys.readouterr().err


def test_the_budget_rows_at_disks_cost_and_at_a_third_of_it():
    disk = {"trajectory": 28.2, "vision": 30.5}
    assert disk_budget(disk) == 29  # <= DISK's evaluations + 1 on both branches
    labels = [s.label for s in third_budget_specs(PolicyEvalConfig(), disk)]
    assert "fixed budget=29 (DISK's), linear" in labels and "error_control budget=29 (DISK's), linear" in labels
    assert "fixed budget=9 (DISK / 3), linear" in labels
    # a budget the grid runs already is not run twice
    assert not any("budget=30" in v.label for v in third_budget_specs(PolicyEvalConfig(), {"trajectory": 29.5, "vision": 31}))
