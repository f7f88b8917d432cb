"""The load test runs headless against a local stack, writes its reports and enforces its bounds."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def run(*args):
    return subprocess.run(
        [
            sys.executable,
            str(ROOT / "loadtest" / "run.py"),
            "--model",
            "analytic",
            "--seconds",
            "5",
            "--users",
            "2",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_loadtest_passes_and_writes_reports(tmp_path):
    p = run("--out", str(tmp_path / "ok"))
    assert p.returncode == 0, p.stderr
    assert "PASS" in p.stdout
    assert (tmp_path / "ok" / "report.html").stat().st_size > 0
    assert "whole stream" in (tmp_path / "ok" / "stats_stats.csv").read_text()
    assert "time to first frame" in (tmp_path / "ok" / "stats_stats.csv").read_text()
    # the exact durations the figures come from (locust's CSV rounds them)
    streams = [json.loads(line) for line in (tmp_path / "ok" / "streams.jsonl").read_text().splitlines()]
    assert streams and all(
        s["error"] is None and s["frames"] == 3 and s["total_s"] >= s["first_s"] > 0 for s in streams
    )


def test_stream_stats_are_exact_and_count_failures():
    sys.path.insert(0, str(ROOT / "loadtest"))
    import batching
    import stack

    ok = [{"total_s": 10.0 + i / 10, "first_s": 1.0, "frames": 3, "error": None} for i in range(20)]
    bad = [{"total_s": 0.1, "first_s": None, "frames": 0, "error": "HTTP 503"}]
    r = stack.stream_stats(ok + bad, steps=3, seconds=60)
    assert (r["streams"], r["failures"], r["steps_per_s"]) == (21, 1, 1.0)
    assert r["p95_s"] == pytest.approx(11.805)  # locust's histogram would give 12
    ci = batching.p95_ratio_ci([0.5 * t for t in r["stream_s"]], r["stream_s"])
    assert ci.value == pytest.approx(0.5) and ci.lo < ci.value < ci.hi


def test_loadtest_fails_above_its_p95_bound(tmp_path):
    p = run("--out", str(tmp_path / "bad"), "--max-p95-s", "0.0001")
    assert p.returncode == 1 and "FAIL: p95" in p.stderr


def test_loadtest_fails_above_its_failure_ratio_bound(tmp_path):
    # rollouts longer than the gateway allows are refused (422): every stream fails
    p = run("--out", str(tmp_path / "refused"), "--steps", "500")
    assert p.returncode == 1 and "FAIL: failure ratio" in p.stderr, p.stderr[-2000:]
