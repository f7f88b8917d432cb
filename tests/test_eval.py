"""The evaluation runner end to end on the analytic backend (seconds), and its report."""

import json

from disk.evaluation.runner import EvalConfig, evaluate, figure, render


def test_evaluation_report(tmp_path):
    cfg = EvalConfig(model="analytic", scenes=2, steps=3, ablation_steps=2, windows=1, out=None, figure=None)
    report = evaluate(cfg)
    json.dumps(report, default=float)
    cl = report["closed_loop"]
    assert {"none", "disk", "disk, reuse linear"} <= set(cl)
    assert any(k.startswith("uniform (N=") for k in cl)
    assert "deviation_psnr_db" not in cl["none"] and cl["disk"]["deviation_psnr_db"] > 20
    assert cl["none"]["evaluations_per_step"] == {"trajectory": 100.0, "vision": 100.0}
    assert cl["disk"]["evaluations_total_per_step"] < 200
    ol = report["open_loop"]
    assert set(ol) == {"none", "disk", "constant velocity"} and set(ol["disk"]) >= {"1s", "2s", "3s"}
    ab = report["ablations"]
    assert {"theta=0.005", "C_max=8", "W=0", "eps=0.01", "gamma=1.5, lambda=1.0"} <= set(ab)
    assert ab["gamma=1.5, lambda=1.0"]["warmup_monotone"]
    # a larger stall threshold only adds computes
    assert ab["eps=0.01"]["evaluations_total_per_step"] >= ab["eps=1e-06"]["evaluations_total_per_step"]
    text = render(report, cfg)
    assert "Open loop" in text and "Ablations" in text
    figure(report, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
