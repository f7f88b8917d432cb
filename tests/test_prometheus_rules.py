"""The Prometheus recording and alerting rules (docker/prometheus-rules.yml) through promtool: they
check, their unit tests (docker/prometheus-rules.test.yml) pass, and those tests fail when an alert's
threshold is moved (they test the thresholds, not only the syntax)."""

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

DOCKER = Path(__file__).resolve().parents[1] / "docker"
RULES = DOCKER / "prometheus-rules.yml"
TESTS = DOCKER / "prometheus-rules.test.yml"

pytestmark = pytest.mark.skipif(shutil.which("promtool") is None, reason="Debian's prometheus is not installed (make test installs it)")


def promtool(*args, cwd=DOCKER) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", *args], capture_output=True, text=True, cwd=cwd, timeout=120, check=False)


def test_rules_check():
    r = promtool("check", "rules", str(RULES))
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr


def test_rules_unit_tests_pass_and_cover_every_alert():
    r = promtool("test", "rules", str(TESTS))
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr
    alerts = {rule["alert"] for g in yaml.safe_load(RULES.read_text())["groups"] for rule in g["rules"] if "alert" in rule}
    tested = {t["alertname"] for case in yaml.safe_load(TESTS.read_text())["tests"] for t in case.get("alert_rule_test", [])}
    assert alerts == tested == {"DiskSkipRatioCollapsed", "DiskGatewayErrorRatioHigh", "DiskTimeToFirstFrameSlow", "DiskNoTritonUp"}
    # each alert is tested both firing and silent
    for name in alerts:
        cases = [t for case in yaml.safe_load(TESTS.read_text())["tests"] for t in case.get("alert_rule_test", []) if t["alertname"] == name]
        assert any(t["exp_alerts"] for t in cases) and any(not t["exp_alerts"] for t in cases), name


@pytest.mark.parametrize("alert,old,new", [
    ("DiskSkipRatioCollapsed", "< 0.2", "< 0.05"),
    ("DiskGatewayErrorRatioHigh", "> 0.05", "> 0.5"),
    ("DiskTimeToFirstFrameSlow", "> 10", "> 60"),
    ("DiskNoTritonUp", "== 0", "== 1"),
])
def test_the_unit_tests_fail_when_a_threshold_moves(tmp_path, alert, old, new):
    doc = yaml.safe_load(RULES.read_text())
    (rule,) = [r for g in doc["groups"] for r in g["rules"] if r.get("alert") == alert]
    assert old in rule["expr"]
    rule["expr"] = rule["expr"].replace(old, new)
    (tmp_path / RULES.name).write_text(yaml.safe_dump(doc))
    shutil.copy(TESTS, tmp_path / TESTS.name)
    r = promtool("test", "rules", TESTS.name, cwd=tmp_path)
    assert r.returncode != 0 and alert in r.stdout + r.stderr, r.stdout + r.stderr
