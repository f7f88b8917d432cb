"""Deployment files: the compose file against the Compose schema, the Dockerfiles, the provisioning
(the dashboard's queries against a real Prometheus: test_dashboard.py)."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def compose_schema():
    import sys

    path = Path(sys.prefix) / "share" / "disk" / "compose_spec.json"
    if not path.exists():
        pytest.skip("the Compose schema is fetched by `make test` (from the docker-compose wheel)")
    return json.loads(path.read_text())


def test_compose_file_matches_the_compose_schema():
    import jsonschema

    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    # the schema names draft 2019-09 in a form jsonschema does not look up: say it outright
    jsonschema.Draft201909Validator(compose_schema()).validate(doc)
    assert set(doc["services"]) == {"triton", "gateway", "prometheus", "grafana"}
    for svc in ("triton", "gateway"):
        assert (ROOT / doc["services"][svc]["build"]["dockerfile"]).exists()
    # the files the containers mount exist
    for vol in doc["services"]["prometheus"]["volumes"] + doc["services"]["grafana"]["volumes"]:
        assert (DOCKER / vol.split(":")[0]).exists(), vol


INSTRUCTIONS = {"FROM", "RUN", "CMD", "LABEL", "EXPOSE", "ENV", "ADD", "COPY", "ENTRYPOINT", "VOLUME", "USER",
                "WORKDIR", "ARG", "ONBUILD", "STOPSIGNAL", "HEALTHCHECK", "SHELL"}


def dockerignored():
    return [line for line in (ROOT / ".dockerignore").read_text().splitlines() if line and not line.startswith("#")]


@pytest.mark.parametrize("name", ["triton.Dockerfile", "gateway.Dockerfile"])
def test_dockerfiles_parse_and_copy_what_exists(name):
    """Each Dockerfile through BuildKit's own parser (the `dockerfile` package wraps it): known
    instructions, a pinned base image, exec-form CMD and HEALTHCHECK, and every COPY source present
    in the build context (the repository root) and not excluded by .dockerignore."""
    dockerfile = pytest.importorskip("dockerfile")
    import fnmatch

    cmds = dockerfile.parse_file(str(DOCKER / name))
    assert all(c.cmd.upper() in INSTRUCTIONS for c in cmds), [c.cmd for c in cmds]
    base = next(c for c in cmds if c.cmd.upper() != "ARG")
    assert base.cmd.upper() == "FROM" and ":" in base.value[0] and not base.value[0].endswith(":latest")
    assert [c for c in cmds if c.cmd.upper() == "CMD"][-1].json
    health = [c for c in cmds if c.cmd.upper() == "HEALTHCHECK"]
    assert health and "CMD" in health[0].value
    ignored = dockerignored()
    for c in cmds:
        if c.cmd.upper() in ("COPY", "ADD"):
            assert not any(f.startswith("--from") for f in c.flags)
            for src in c.value[:-1]:
                assert (ROOT / src).exists(), f"{name}: COPY {src} is not in the build context"
                assert not any(fnmatch.fnmatch(src, pat) for pat in ignored), f"{name}: {src} is .dockerignored"
    assert {".venv", ".git"} <= set(ignored)


def test_dockerfiles_and_provisioning_are_consistent():
    triton = (DOCKER / "triton.Dockerfile").read_text()
    assert "nvcr.io/nvidia/tritonserver:" in triton and "--model-config-name=gpu" in triton
    # the Triton image's Python must be one the package supports (24.10: Python 3.10)
    assert 'requires-python = ">=3.10"' in (ROOT / "pyproject.toml").read_text()
    prom = yaml.safe_load((DOCKER / "prometheus.yml").read_text())
    targets = {t for job in prom["scrape_configs"] for sc in job["static_configs"] for t in sc["targets"]}
    assert targets == {"triton:8002", "gateway:8080"}
    ds = yaml.safe_load((DOCKER / "grafana/provisioning/datasources/prometheus.yml").read_text())
    uid = ds["datasources"][0]["uid"]
    dash = json.loads((DOCKER / "grafana/dashboards/disk.json").read_text())
    # the panels use the dashboard's datasource variable, provisioned Prometheus first (test_dashboard.py)
    assert all(p["datasource"]["uid"] == "${datasource}" for p in dash["panels"])
    assert next(v for v in dash["templating"]["list"] if v["name"] == "datasource")["current"]["value"] == uid
    ids = [p["id"] for p in dash["panels"]]
    assert len(set(ids)) == len(ids) and dash["uid"] and dash["title"]
    cells = set()  # no two panels overlap on Grafana's 24-column grid
    for p in dash["panels"]:
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24, p["title"]
        mine = {(x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])}
        assert not cells & mine, p["title"]
        cells |= mine
    titles = " ".join(p["title"] for p in dash["panels"]).lower()
    for needle in ("skip ratio", "computed / skipped", "gate", "p95", "first frame", "queue", "compute time"):
        assert needle in titles, needle


@pytest.mark.skipif(shutil.which("promtool") is None, reason="Debian's prometheus is not installed (make test installs it)")
def test_prometheus_config_passes_promtool():
    r = subprocess.run(["promtool", "check", "config", str(DOCKER / "prometheus.yml")], capture_output=True, text=True)
    assert r.returncode == 0 and "SUCCESS" in r.stdout, r.stdout + r.stderr


def test_the_wheel_the_images_install_holds_the_weights_and_the_viewer(tmp_path):
    """The images install the package without -e: what `disk serve` reads at run time must be in the wheel."""
    import sys
    import zipfile

    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    wheel = next(tmp_path.glob("disk_serve-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("disk/weights/tiny.safetensors", "disk/gateway/static/index.html", "disk/triton/models.py",
                   "disk_client/gateway.py", "disk_client/triton.py"):
        assert needed in names, needed
    assert not any(n.startswith(("tests/", "loadtest/")) for n in names)
