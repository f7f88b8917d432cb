"""``disk eval``: the runner end to end on the analytic backend (seconds), its statistics and its
report, the decision counts on hand-made diffs, and ``disk eval --quick`` as a user runs it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from disk.evaluation.plan import GATE_VARIANTS, EvalConfig, pareto_specs
from disk.evaluation.report import figure, render, result_command
from disk.evaluation.runner import evaluate, main
from disk.evaluation.running import decision_counts, seam_ratio
from disk.orchestration.controller import BranchController
from disk_client.protocol import DiskConfig

ROOT = Path(__file__).resolve().parents[2]

SMALL = dict(
    model="analytic",
    scenes=3,
    windows=2,
    steps=3,
    pareto_steps=2,
    diffusion_steps=30,
    batch=2,
    resamples=200,
    uniform_fractions=(0.2, 0.5),
    thetas=(0.01, 0.03),
    max_skips=(4, 8),
    out=None,
    figure=None,
)


@pytest.fixture(scope="module")
def report():
    return evaluate(EvalConfig(**SMALL), progress=False)


@pytest.mark.slow
def test_report_targets_baselines_and_intervals(report):
    json.dumps(report, default=float)
    ol, cl = report["open_loop"], report["closed_loop"]
    assert ol["windows"] == 6 and len(report["scenes"]) == 3 and min(report["scenes"]) >= 1_000_000
    assert set(ol["targets"]) == {
        "next-frame PSNR",
        "trajectory L2 at 1s",
        "trajectory L2 at 2s",
        "trajectory L2 at 3s",
    }
    assert set(cl["targets"]) == {"no_collision", "drivable_area", "progress", "comfort", "patch seams"}
    for t in list(ol["targets"].values()) + list(cl["targets"].values()):
        assert t["value"]["lo"] <= t["value"]["value"] <= t["value"]["hi"]
        assert t["baseline_name"] and isinstance(t["met"], bool)
        assert not t["met_with_ci"] or t["met"]
    # the baselines are what they say: copy-last from the units, constant velocity from the world
    psnr = ol["targets"]["next-frame PSNR"]
    mse = np.asarray(ol["units"]["copy-last"]["mse"])
    assert psnr["baseline"]["value"] == pytest.approx(10 * np.log10(255**2 / mse.mean()))
    assert cl["targets"]["no_collision"]["baseline"]["value"] == 1.0


@pytest.mark.slow
def test_pareto_rows_fronts_and_gate(report):
    rows = report["pareto"]["rows"]
    fam = {r["family"] for r in rows.values()}
    assert fam == {"uniform", "disk", "ancestor", "gate"}
    assert {r["config"]["reuse"] for r in rows.values() if r["family"] == "uniform"} == {"hold", "linear"}
    anc = [r for r in rows.values() if r["family"] == "ancestor"]
    assert all(r["config"]["gate"] == "none" and r["config"]["gamma"] == 0 and r["config"]["lambda"] == 0 for r in anc)
    uni = [r for r in rows.values() if r["family"] == "uniform"]
    assert sorted({r["evals"]["vision"]["value"] for r in uni}) == [6.0, 15.0]
    assert any(r["front_vision"] for r in rows.values()) and any(r["front_trajectory"] for r in rows.values())
    # the front is computed: no row on it is dominated by another
    pts = [(r["evals"]["vision"]["value"], r["psnr_db"]["value"], r["front_vision"]) for r in rows.values()]
    for x, y, on in pts:
        dominated = any(x2 <= x and y2 >= y and (x2 < x or y2 > y) for x2, y2, _ in pts)
        assert on == (not dominated)
    for r in rows.values():
        assert len(r["psnr_db_per_step"]) == 2 and len(r["traj_l2_m_per_step"]) == 2
    g = report["gate"]["reuse"]
    assert set(g) == {"hold", "linear"} and set(g["hold"]["variants"]) == set(GATE_VARIANTS)
    for reuse in g.values():
        for c in reuse["decisions"].values():
            ended = c["ended_by_cap"] + c["ended_by_test"] + c["ended_by_gate"] + c["ended_by_stall"]
            assert ended + c["open_at_end"] == c["runs"] and c["cap_while_test_passes"] <= c["ended_by_cap"]
    text = render(report, EvalConfig(**SMALL))
    for needle in (
        "Targets",
        "copy last frame",
        "constant velocity",
        "Pareto",
        "front",
        "The gate, examined",
        "ended by the cap",
        "torch thread",
        "min",
    ):
        assert needle in text


@pytest.mark.slow
def test_figure(report, tmp_path):
    figure(report, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_plan_holds_every_family_and_the_sizes_of_the_issue():
    cfg = EvalConfig()
    assert cfg.scenes >= 16 and cfg.scenes * cfg.windows >= 64 and cfg.steps == 20
    specs = pareto_specs(cfg)
    labels = [s.label for s in specs]
    assert len(labels) == len(set(labels))
    disk = [s.config for s in specs if s.family == "disk"]
    assert {(c.max_skips, c.reuse) for c in disk} == {(4, "hold"), (8, "hold"), (4, "linear"), (8, "linear")}
    assert all(c.gate == "trajectory_to_vision" for c in disk)  # DISK's grid uses the paper's gate
    assert {s.config.gate for s in specs if s.family == "gate"} == set(GATE_VARIANTS)


def test_decision_counts_cap_versus_test():
    k = 40
    cfg = DiskConfig(diffusion_steps=k)

    def record(diffs):
        c = BranchController(cfg, torch.tensor([3]), torch.tensor([0.01], dtype=torch.float64), 1)
        for i, d in enumerate(diffs):
            c.decide(i)
            c.observe_diff(i, torch.tensor([d], dtype=torch.float32))
        return c.record()

    affine = record([1.0 - 0.01 * i for i in range(k)])  # the test always passes: the cap ends every run
    c = decision_counts([{"vision": affine}], "vision")
    assert c["runs"] > 3 and c["ended_by_cap"] == c["runs"] - c["open_at_end"] and c["ended_by_test"] == 0
    assert c["cap_while_test_passes"] == c["ended_by_cap"]
    assert c["skips"] == int((~affine.decisions).sum())
    kinked = record([1.0 if (i // 3) % 2 else 2.0 for i in range(k)])  # the test fails at every kink
    c2 = decision_counts([{"vision": kinked}], "vision")
    assert c2["ended_by_test"] > 0 and c2["test_passed"] < c2["test_consulted"]


def test_seam_ratio_sees_a_patch_grid():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (2, 32, 64, 3)).astype(np.uint8)  # no grid: boundaries are like any pixel pair
    blocks = np.repeat(np.repeat(rng.integers(0, 255, (2, 4, 8, 3)), 8, 1), 8, 2).astype(np.uint8)
    assert seam_ratio(noise, 8) == pytest.approx(np.ones(2), abs=0.1)
    assert (seam_ratio(blocks, 8) > 10).all()


@pytest.mark.slow
def test_progress_bar_only_when_asked(capsys):
    cfg = EvalConfig(**{**SMALL, "scenes": 1, "windows": 1, "steps": 1, "pareto_steps": 1})
    evaluate(cfg, progress=True)
    err = capsys.readouterr().err
    assert "estimated" in err and "est. s" in err
    evaluate(cfg, progress=False)
    assert "est. s" not in capsys.readouterr().err


@pytest.mark.slow
def test_disk_eval_quick_as_a_user_runs_it(tmp_path):
    """``disk eval --quick`` on the default model: the section lands in the benchmarks file with its
    command, and no progress bar is written to a stderr that is not a terminal."""
    bench = tmp_path / "BENCHMARKS.md"
    bench.write_text("# Benchmarks\n\n<!-- bench:other:start -->\nkept\n<!-- bench:other:end -->\n")
    env = dict(os.environ, PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}")
    cmd = [
        sys.executable,
        "-m",
        "disk.cli",
        "eval",
        "--quick",
        "--threads",
        "1",
        "--out",
        str(bench),
        "--json",
        str(tmp_path / "eval.json"),
        "--figure",
        str(tmp_path / "pareto.png"),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    text = bench.read_text()
    assert "kept" in text and "<!-- bench:eval:start -->" in text and "disk eval --quick" in text
    assert "next-frame PSNR" in text and "The gate, examined" in text
    assert "estimated" in p.stderr and "done in" in p.stderr and "est. s" not in p.stderr
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert rep["settings"]["quick"] and rep["seconds"] > 0 and rep["estimate_s"] > 0
    assert (tmp_path / "pareto.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--scenes", "0"], "--scenes"),
        (["--windows", "99"], "--windows"),
        (["--steps", "2", "--pareto-steps", "3"], "--pareto-steps"),
        (["--diffusion-steps", "1"], "--diffusion-steps"),
        (["--threads", "0"], "--threads"),
        (["--checkpoint", "/nonexistent/x.safetensors"], "--checkpoint"),
        (["--model", "epona"], "--model"),
    ],
)
def test_bad_eval_arguments_exit_2_naming_the_flag(capsys, args, needle):
    with pytest.raises(SystemExit) as e:
        main(["--model", "analytic", *args] if "--model" not in args else args)
    assert e.value.code == 2 and needle in capsys.readouterr().err


@pytest.mark.slow
def test_render_from_a_saved_report(report, tmp_path):
    saved = tmp_path / "eval.json"
    saved.write_text(json.dumps(report, default=float))
    out = tmp_path / "B.md"
    assert main(["--render", str(saved), "--out", str(out), "--figure", str(tmp_path / "f.png")]) == 0
    assert "The gate, examined" in out.read_text() and (tmp_path / "f.png").exists()


def test_the_section_names_the_command_without_output_paths():
    assert (
        result_command("disk eval --quick --json /x/e.json --out=B.md --figure f.png --threads 1")
        == "disk eval --quick --threads 1"
    )


def test_constant_acceleration_baseline():
    """Steady motion: constant acceleration is constant velocity; a changing one keeps changing,
    damped per frame, with the lateral motion held."""
    from disk.evaluation.running import CA_DAMPING, constant_acceleration, constant_velocity

    steady = np.tile(np.array([[2.0, 0.01, 0.5]]), (3, 1))[None]
    np.testing.assert_allclose(constant_acceleration(steady, 15), constant_velocity(steady[:, -1], 15), atol=1e-12)
    speeding = np.array([[[2.0, 0.0, 0.0], [2.1, 0.05, 0.0]]])
    ca = constant_acceleration(speeding, 3)
    d = CA_DAMPING
    assert ca[0, 0].tolist() == pytest.approx([2.1 + 0.1 * d, 0.05, 0.0])
    assert ca[0, 2, 0] == pytest.approx(3 * 2.1 + 0.1 * (d + (d + d**2) + (d + d**2 + d**3)))
