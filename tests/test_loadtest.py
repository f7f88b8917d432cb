"""The load test runs headless against a local stack, writes its reports and enforces its bounds."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(*args):
    return subprocess.run([sys.executable, str(ROOT / "loadtest" / "run.py"), "--model", "analytic", "--seconds", "5",
                           "--users", "2", *args], capture_output=True, text=True, timeout=300)


def test_loadtest_passes_and_writes_reports(tmp_path):
    p = run("--out", str(tmp_path / "ok"))
    assert p.returncode == 0, p.stderr
    assert "PASS" in p.stdout
    assert (tmp_path / "ok" / "report.html").stat().st_size > 0
    assert "whole stream" in (tmp_path / "ok" / "stats_stats.csv").read_text()
    assert "time to first frame" in (tmp_path / "ok" / "stats_stats.csv").read_text()


def test_loadtest_fails_above_its_p95_bound(tmp_path):
    p = run("--out", str(tmp_path / "bad"), "--max-p95-s", "0.0001")
    assert p.returncode == 1 and "FAIL: p95" in p.stderr


def test_loadtest_fails_above_its_failure_ratio_bound(tmp_path):
    # rollouts longer than the gateway allows are refused (422): every stream fails
    p = run("--out", str(tmp_path / "refused"), "--steps", "500")
    assert p.returncode == 1 and "FAIL: failure ratio" in p.stderr, p.stderr[-2000:]
