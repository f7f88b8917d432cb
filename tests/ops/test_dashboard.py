"""The Grafana dashboard and the Prometheus rules against a real Prometheus scraping a local gateway and
Triton after a few rollouts: every panel's queries (with Grafana's variables filled in as Grafana
would) return data, the template variables find the jobs and instances, the recording rules record and
the alerting rules load without an evaluation error."""

import json
import re
import shutil
import subprocess
import time
import types
import urllib.parse
from pathlib import Path
from typing import get_args

import httpx
import pytest
import yaml

from backend_stub import over_stub
from gateway_server import Gateway, free_port, settings

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
DASHBOARD = DOCKER / "grafana" / "dashboards" / "disk.json"
RULES = DOCKER / "prometheus-rules.yml"
# NVIDIA's container releases and the Triton server version each holds
TRITON_RELEASES = {"2.51.0": "24.10"}
# Triton exports these only with GPUs (--allow-gpu-metrics): no data from the CPU server here
GPU_METRICS = ("nv_gpu_utilization", "nv_gpu_memory_used_bytes", "nv_gpu_memory_total_bytes",
               "nv_gpu_power_usage", "nv_gpu_power_limit")
# Grafana's "All" for the job / instance variables (their allValue) and a rate window
GRAFANA_VALUES = {"$__rate_interval": "1m", "$job": ".*", "$instance": ".*"}


def dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def grafana_expr(expr: str) -> str:
    """A panel's query as Grafana sends it, with the dashboard's variables at "All"."""
    for k, v in GRAFANA_VALUES.items():
        expr = expr.replace(k, v)
    assert "$" not in expr, expr
    return expr


def dashboard_expressions():
    return [(p["title"], t["expr"]) for p in dashboard()["panels"] for t in p["targets"]]


def metric_names(expr: str) -> set:
    return set(re.findall(r"\b((?:nv|disk)_[a-z_]+)\{", expr))


def test_dashboard_variables_panels_and_descriptions():
    dash = dashboard()
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert set(variables) == {"datasource", "job", "instance"}
    assert variables["datasource"]["type"] == "datasource" and variables["datasource"]["query"] == "prometheus"
    ds = yaml.safe_load((DOCKER / "grafana/provisioning/datasources/prometheus.yml").read_text())["datasources"][0]
    assert variables["datasource"]["current"]["value"] == ds["uid"]
    for name in ("job", "instance"):
        v = variables[name]
        assert v["type"] == "query" and v["includeAll"] and v["multi"] and v["allValue"] == GRAFANA_VALUES["$" + name]
        assert v["datasource"]["uid"] == "${datasource}"
    assert "$job" in variables["instance"]["definition"]  # the instances of the chosen jobs
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == "${datasource}", p["title"]
        assert len(p.get("description", "")) > 40, p["title"]
        for t in p["targets"]:
            assert t["datasource"]["uid"] == "${datasource}", p["title"]
            e = t["expr"]
            assert "[1m]" not in e and not re.search(r"\[\d+[smh]\]", e), (p["title"], e)  # $__rate_interval
            if "rate(" in e:
                assert "[$__rate_interval]" in e, (p["title"], e)
            # every selector filters by the job and instance variables
            for selector in re.findall(r"\b(?:nv|disk)_[a-z_]+(\{[^}]*\})?", e):
                assert 'job=~"$job"' in selector and 'instance=~"$instance"' in selector, (p["title"], e)
    names = set().union(*(metric_names(e) for _, e in dashboard_expressions()))
    for needed in ("nv_inference_pending_request_count", "disk_gateway_backend_up", "nv_gpu_utilization",
                   "nv_gpu_memory_used_bytes", "nv_gpu_power_usage"):
        assert needed in names, needed


def gateway_series() -> dict:
    """The gateway's exported series at start: sample name -> the label sets (every label value is
    pre-created, so the label values are all there)."""
    from disk.gateway.metrics import GatewayMetrics

    out: dict = {}
    for family in GatewayMetrics(lambda: {"127.0.0.1:8001": True}).registry.collect():  # one backend server
        for sample in family.samples:
            out.setdefault(sample.name, []).append(dict(sample.labels))
    return out


def triton_series() -> dict:
    """The same for the DISK metrics on Triton's endpoint: disk.triton.metrics over a stub of the Triton
    python backend's module that records each metric's family and labels (and a histogram's le)."""
    out: dict = {}

    class MetricFamily:
        COUNTER, GAUGE, HISTOGRAM = "counter", "gauge", "histogram"

        def __init__(self, name, description, kind):
            self.name, self.kind = name, kind
            assert description

        def Metric(self, labels, buckets=None):  # noqa: N802 - the Triton API's name
            if self.kind == self.HISTOGRAM:
                assert buckets
                out.setdefault(self.name + "_bucket", []).append({**labels, "le": "+Inf"})
                for suffix in ("_count", "_sum"):
                    out.setdefault(self.name + suffix, []).append(dict(labels))
            else:
                out.setdefault(self.name, []).append(dict(labels))
            return types.SimpleNamespace(increment=lambda v: None, observe=lambda v: None)

    with over_stub("disk.triton.metrics", MetricFamily=MetricFamily) as metrics:
        metrics.RolloutMetrics()
        for model in ("trajdit", "visdit"):
            metrics.BranchMetrics(model)
    return out


def test_panel_queries_name_exported_metrics_labels_and_values():
    """Without a Prometheus: every DISK metric a panel queries is exported (by the gateway or Triton's
    orchestrator), every label it matches, groups by or shows in the legend is one of that metric's, and
    every value it matches exactly is exported; the policy panels cover the policies exactly."""
    from disk_client.protocol import Policy

    exported = {**gateway_series(), **triton_series()}
    scrape = {"job", "instance"}  # Prometheus adds them to every series
    for p in dashboard()["panels"]:
        for t in p["targets"]:
            e = t["expr"]
            names = metric_names(e)
            labels = set(scrape)
            for name, matchers in re.findall(r"\b((?:nv|disk)_[a-z_]+)\{([^}]*)\}", e):
                if name.startswith("nv_"):
                    continue
                assert name in exported, (p["title"], name)
                own = set().union(*exported[name])
                labels |= own
                for label, op, value in re.findall(r'(\w+)\s*(=~|!~|!=|=)\s*"([^"]*)"', matchers):
                    if label in scrape:
                        continue
                    assert label in own, (p["title"], name, label)
                    if op == "=":
                        assert value in {s.get(label) for s in exported[name]}, (p["title"], name, label, value)
            if any(n.startswith("nv_") for n in names):
                continue  # Triton's own metrics: their labels are Triton's
            grouped = {x.strip() for by in re.findall(r"\bby \(([^)]*)\)", e) for x in by.split(",")}
            assert grouped <= labels, (p["title"], grouped - labels)
            shown = set(re.findall(r"\{\{(\w+)\}\}", t.get("legendFormat", "")))
            assert shown <= grouped - {"le"}, (p["title"], shown)
    panels = {p["title"]: p for p in dashboard()["panels"]}
    for title, metric in (("Skip ratio by policy", "disk_diffusion_steps_total"),
                          ("Probes per second by policy", "disk_network_probes_total")):
        (target,) = panels[title]["targets"]
        assert metric in target["expr"] and "by (branch, policy)" in target["expr"], title
        assert {s["policy"] for s in exported[metric]} == set(get_args(Policy)), metric
    skipped = panels["Skip ratio by policy"]["targets"][0]["expr"]
    assert 'decision="skipped"' in skipped and skipped.count("disk_diffusion_steps_total") == 2
    for name in ("disk_gateway_diffusion_steps_total", "disk_gateway_network_probes_total",
                 "disk_gateway_skip_ratio_bucket"):
        assert {s["policy"] for s in exported[name]} == set(get_args(Policy)), name
    # the deprecated names (issue 29) are still exported, and no panel or rule queries them
    for old in ("disk_network_evaluations_total", "disk_gateway_network_evaluations_total"):
        assert old in exported and old not in DASHBOARD.read_text() and old not in RULES.read_text(), old


def test_gpu_panel_metrics_are_tritons_own():
    """The GPU metrics' names are in the Triton server library of the release tested (its string
    literals: the compiler keeps at least their first 15 characters together)."""
    pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
    import pytriton

    libs = list((Path(pytriton.__file__).resolve().parent.parent / "nvidia_pytriton.libs").glob("libtritonserver*.so*"))
    assert libs
    blob = libs[0].read_bytes()
    dashboard_gpu = {n for _, e in dashboard_expressions() for n in metric_names(e) if n.startswith("nv_gpu_")}
    assert dashboard_gpu <= set(GPU_METRICS), dashboard_gpu
    for name in dashboard_gpu | {"nv_inference_pending_request_count"}:
        assert name[:15].encode() in blob, name


def wait_ready(base: str, timeout: float = 60) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            if httpx.get(base + "/-/ready", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        assert time.time() < deadline, "prometheus did not start"
        time.sleep(0.3)


def query(base: str, expr: str) -> list:
    q = httpx.get(base + "/api/v1/query?query=" + urllib.parse.quote(expr), timeout=10).json()
    assert q["status"] == "success", (expr, q)
    return q["data"]["result"]


@pytest.mark.skipif(shutil.which("prometheus") is None, reason="Debian's prometheus is not installed (make test installs it)")
@pytest.mark.triton
@pytest.mark.slow
def test_every_panel_variable_and_rule_against_a_real_prometheus(tmp_path):
    pytest.importorskip("pytriton")
    from disk.gateway.app import create_app
    from disk.gateway.triton_backend import TritonBackend
    from disk.triton.launcher import TritonServer

    triton = TritonServer.on_free_ports(env={"DISK_MODEL": "analytic"}, log_file=tmp_path / "t.log").start(timeout=180)
    try:
        # the Triton image is the release of the server tested here
        version = httpx.get(f"http://{triton.http_url}/v2").json()["version"]
        assert f"tritonserver:{TRITON_RELEASES[version]}-py3" in (DOCKER / "triton.Dockerfile").read_text()
        s = settings(backend="triton", triton_urls=triton.grpc_url)
        with Gateway(create_app(TritonBackend(s.triton_url_list), s)) as g:
            port = free_port()
            cfg = tmp_path / "prometheus.yml"
            cfg.write_text(yaml.safe_dump({
                "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
                "rule_files": [str(RULES)],
                "scrape_configs": [
                    {"job_name": "triton", "static_configs": [{"targets": [f"127.0.0.1:{triton.metrics_port}"]}]},
                    {"job_name": "gateway", "static_configs": [{"targets": [f"127.0.0.1:{g.port}"]}]},
                ],
            }))
            prom = subprocess.Popen(["prometheus", f"--config.file={cfg}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                                     f"--web.listen-address=127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                base = f"http://127.0.0.1:{port}"
                wait_ready(base)
                time.sleep(2.5)  # a scrape before the rollouts
                for seed in range(3):
                    r = httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "seed": seed, "stream": False}, timeout=60)
                    assert r.status_code == 200
                    time.sleep(1.0)
                # a driven session (through Triton's disk_drive), with one refused message
                from websockets.sync.client import connect

                with connect(g.url.replace("http://", "ws://") + "/v1/drive") as ws:
                    ws.send(json.dumps({"type": "open", "seed": 1, "disk": {"diffusion_steps": 10}}))
                    opened = json.loads(ws.recv(timeout=60))
                    plan = [[2.0 * (k + 1), 0.0, 0.0] for k in range(opened["traj_len"])]
                    for msg in ({"type": "step", "plan": plan}, {"type": "step", "plan": plan[:2]}, {"type": "close"}):
                        ws.send(json.dumps(msg))
                        assert json.loads(ws.recv(timeout=60))["type"] in ("frame", "error", "closed")
                time.sleep(4.0)  # scrapes and rule evaluations after them

                # the variables: label_values(up, job) and label_values(up{job=~"$job"}, instance)
                jobs = {s["metric"]["job"] for s in query(base, "up")}
                assert jobs == {"triton", "gateway"}
                instances = {s["metric"]["instance"] for s in query(base, 'up{job=~".*"}')}
                assert instances == {f"127.0.0.1:{triton.metrics_port}", f"127.0.0.1:{g.port}"}

                missing = []
                for title, expr in dashboard_expressions():
                    result = query(base, grafana_expr(expr))
                    if not result and not metric_names(expr) <= set(GPU_METRICS):
                        missing.append(title)
                    # one job chosen: the panel keeps the series of that job
                    for job in jobs:
                        query(base, grafana_expr(expr.replace("$job", job)))
                assert not missing, missing
                # the gateway's own view of its Triton server
                (up,) = query(base, "disk_gateway_backend_up")
                assert up["metric"]["server"] == triton.grpc_url and up["value"][1] == "1"

                # the rules: each recording rule records, each alert loads and evaluates cleanly,
                # none fires on this healthy stack
                doc = yaml.safe_load(RULES.read_text())
                records = [r["record"] for grp in doc["groups"] for r in grp["rules"] if "record" in r]
                alerts = {r["alert"] for grp in doc["groups"] for r in grp["rules"] if "alert" in r}
                assert alerts == {"DiskSkipRatioCollapsed", "DiskGatewayErrorRatioHigh", "DiskTimeToFirstFrameSlow", "DiskNoTritonUp",
                                  "DiskGatewaySaturated"}
                for record in records:
                    assert query(base, record), record
                loaded = httpx.get(base + "/api/v1/rules", timeout=10).json()["data"]["groups"]
                rules = [r for grp in loaded for r in grp["rules"]]
                assert {r["name"] for r in rules} == set(records) | alerts
                for r in rules:
                    assert r["health"] == "ok", (r["name"], r.get("lastError"))
                    if r["name"] in ("DiskGatewayErrorRatioHigh", "DiskTimeToFirstFrameSlow", "DiskNoTritonUp"):
                        assert r["state"] == "inactive", (r["name"], r["alerts"])
            finally:
                prom.terminate()
                prom.wait(20)
    finally:
        triton.stop()
