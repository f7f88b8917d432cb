"""The drive scenario of the load test (loadtest/drive_locustfile.py: interactive sessions over
WebSocket /v1/drive) runs headless against a real gateway, reports every step to locust and counts
refusals by their status."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run(out, users="2", env=None):
    return subprocess.run(
        [
            sys.executable,
            str(ROOT / "loadtest" / "run.py"),
            "--scenario",
            "drive",
            "--model",
            "analytic",
            "--seconds",
            "5",
            "--users",
            users,
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
    )


def stats(out):
    with open(out / "stats_stats.csv") as f:
        return {(row["Type"], row["Name"]): row for row in csv.DictReader(f)}


@pytest.mark.slow
def test_drive_sessions_report_their_steps_without_failures(tmp_path):
    p = run(tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "PASS" in p.stdout
    rows = stats(tmp_path)
    steps, opens, closes = rows[("WS", "drive step")], rows[("WS", "open")], rows[("WS", "close")]
    assert int(opens["Request Count"]) > 0 and int(closes["Request Count"]) > 0
    assert int(steps["Request Count"]) >= 3 * int(closes["Request Count"])  # 3 steps a session
    assert int(rows[("", "Aggregated")]["Failure Count"]) == 0
    sessions = [json.loads(line) for line in (tmp_path / "sessions.jsonl").read_text().splitlines()]
    assert sessions and all(s["error"] is None and len(s["steps_s"]) == 3 for s in sessions)
    assert all(0 < t for s in sessions for t in (s["open_s"], s["close_s"], *s["steps_s"]))


@pytest.mark.slow
def test_a_full_gateway_fails_the_sessions_it_refuses_with_429(tmp_path):
    # one driving connection at a time: of 3 users, the others are refused 429 while one drives
    p = run(tmp_path, users="3", env={"DISK_MAX_DRIVE_CONNECTIONS": "1"})
    assert p.returncode == 1 and "FAIL: failure ratio" in p.stderr, p.stdout + p.stderr
    sessions = [json.loads(line) for line in (tmp_path / "sessions.jsonl").read_text().splitlines()]
    refused = [s for s in sessions if s["error"]]
    assert refused and {s["status"] for s in refused} == {429}
    assert any(s["error"] is None and len(s["steps_s"]) == 3 for s in sessions)
    with open(tmp_path / "stats_failures.csv") as f:
        failures = list(csv.DictReader(f))
    assert failures and all(r["Name"] == "open" and "status 429 (busy)" in r["Error"] for r in failures)
    assert sum(int(r["Occurrences"]) for r in failures) == len(refused)


def test_session_stats_count_steps_and_errors_by_status():
    sys.path.insert(0, str(ROOT / "loadtest"))
    import stack

    ok = {"open_s": 0.5, "steps_s": [1.0, 2.0, 3.0], "close_s": 0.1, "error": None, "status": None}
    busy = {"open_s": None, "steps_s": [], "close_s": None, "error": "status 429 (busy)", "status": 429}
    lost = {"open_s": 0.5, "steps_s": [1.0], "close_s": None, "error": "ConnectionClosedError", "status": "transport"}
    r = stack.session_stats([ok, ok, busy, lost], seconds=7)
    assert (r["sessions"], r["failures"], r["steps"], r["steps_per_s"]) == (4, 2, 7, 1.0)
    assert r["errors"] == {"429": 1, "transport": 1} and r["failure_ratio"] == 0.5
    assert r["step_p50_s"] == 2.0 and r["open_p50_s"] == 0.5
