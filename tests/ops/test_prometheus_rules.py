"""The Prometheus recording and alerting rules (docker/prometheus-rules.yml) through promtool: they
check, their unit tests (docker/prometheus-rules.test.yml) pass, and those tests fail when an alert's
threshold is moved (they test the thresholds, not only the syntax); every alert links its runbook, a
section of docs/runbooks.md."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
RULES = DOCKER / "prometheus-rules.yml"
TESTS = DOCKER / "prometheus-rules.test.yml"
RUNBOOKS = ROOT / "docs" / "runbooks.md"
ALERTS = {"DiskSkipRatioCollapsed", "DiskGatewayErrorRatioHigh", "DiskTimeToFirstFrameSlow", "DiskNoTritonUp",
          "DiskGatewaySaturated"}

needs_promtool = pytest.mark.skipif(shutil.which("promtool") is None,
                                    reason="Debian's prometheus is not installed (make test installs it)")


def promtool(*args, cwd=DOCKER) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", *args], capture_output=True, text=True, cwd=cwd, timeout=120, check=False)


@needs_promtool
def test_rules_check():
    r = promtool("check", "rules", str(RULES))
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr


@needs_promtool
def test_rules_unit_tests_pass_and_cover_every_alert():
    r = promtool("test", "rules", str(TESTS))
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr
    alerts = {rule["alert"] for g in yaml.safe_load(RULES.read_text())["groups"] for rule in g["rules"] if "alert" in rule}
    tested = {t["alertname"] for case in yaml.safe_load(TESTS.read_text())["tests"] for t in case.get("alert_rule_test", [])}
    assert alerts == tested == ALERTS
    # each alert is tested both firing and silent
    for name in alerts:
        cases = [t for case in yaml.safe_load(TESTS.read_text())["tests"] for t in case.get("alert_rule_test", []) if t["alertname"] == name]
        assert any(t["exp_alerts"] for t in cases) and any(not t["exp_alerts"] for t in cases), name


@needs_promtool
@pytest.mark.parametrize("alert,old,new", [
    ("DiskSkipRatioCollapsed", "< 0.2", "< 0.05"),
    ("DiskGatewayErrorRatioHigh", "> 0.05", "> 0.5"),
    ("DiskTimeToFirstFrameSlow", "> 10", "> 60"),
    ("DiskNoTritonUp", "== 0", "== 1"),
    ("DiskGatewaySaturated", "> 0.05", "> 0.5"),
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


def markdown_anchors(text: str) -> set[str]:
    """The anchors of a Markdown file's headings, as GitHub makes them: lower case, punctuation other
    than - and _ dropped, spaces to -, a repeated one suffixed -1, -2, ... (code fences skipped)."""
    out, seen, fenced = set(), {}, False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m[1].strip().lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_markdown_anchors_are_githubs():
    assert markdown_anchors("# Runbooks: the alerts\n## DiskNoTritonUp\n```\n# not a heading\n```\n## A b\n## A b") == {
        "runbooks-the-alerts", "disknotritonup", "a-b", "a-b-1"}


def test_every_alert_links_its_runbook_section():
    """Each alert's runbook_url is docs/runbooks.md#<anchor>, the anchor of a heading there that names
    the alert; the runbook has a section for every alert and none for an alert that is gone, and its
    own links between sections land."""
    doc = yaml.safe_load(RULES.read_text())
    rules = [r for g in doc["groups"] for r in g["rules"] if "alert" in r]
    assert {r["alert"] for r in rules} == ALERTS
    text = RUNBOOKS.read_text()
    anchors = markdown_anchors(text)
    for rule in rules:
        url = rule.get("annotations", {}).get("runbook_url")
        assert url, f"{rule['alert']}: no runbook_url"
        path, _, anchor = url.partition("#")
        assert (ROOT / path).resolve() == RUNBOOKS.resolve(), url
        assert anchor in anchors, f"{rule['alert']}: {url} names no heading of {RUNBOOKS.name}"
        assert anchor == markdown_anchors(f"## {rule['alert']}").pop(), url
    sections = set(re.findall(r"^## (\w+)$", text, flags=re.M))
    assert sections == ALERTS, sections ^ ALERTS
    for body in re.split(r"^## ", text, flags=re.M)[1:]:
        for part in ("**What it means.**", "**First checks.**", "**Fixes.**"):
            assert part in body, (body.splitlines()[0], part)
    for link in re.findall(r"\]\(#([^)]+)\)", text):
        assert link in anchors, link
