"""The install split: `make demo` installs the package with the `demo` extra only (torch first, the CPU
build from PyTorch's CPU index), `make test` everything; the demo's commands run without any package
of the Triton, gateway or test extras (their imports blocked)."""

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# what the demo must not need: the Triton server and client, the gateway, sessions, the test tools
NOT_FOR_THE_DEMO = ("pytriton", "tritonclient", "fastapi", "uvicorn", "prometheus_client", "redis", "httpx", "locust", "pytest")


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def names(reqs) -> set:
    return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower() for r in reqs}


def expand(extra: str) -> set:
    """The requirement names an extra brings, its references to the project's own extras followed."""
    p = project()
    out = set()
    for r in p["optional-dependencies"][extra]:
        m = re.fullmatch(r"disk-serve\[([a-z,]+)\]", r)
        if m:
            for e in m.group(1).split(","):
                out |= expand(e)
        else:
            out |= names([r])
    return out


def test_the_demo_extra_and_the_core_hold_no_triton_gateway_or_test_package():
    p = project()
    core = names(p["dependencies"])
    demo = core | expand("demo")
    assert "torch" in core and "av" in demo
    assert not demo & {"nvidia-pytriton", "tritonclient", "fastapi", "uvicorn", "prometheus-client", "redis", "pytest"}
    # the exact pins are only where a bundled binary's version matters
    pinned = [r for r in p["dependencies"] if "==" in r]
    assert not pinned, pinned
    dev = expand("dev")
    for extra in ("video", "triton", "gateway", "loadtest", "test"):
        assert expand(extra) <= dev, extra


def make_n(target: str, tmp_path: Path) -> str:
    r = subprocess.run(["make", "-n", target, f"VENV={tmp_path / 'venv'}"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_make_demo_installs_the_demo_extra_and_make_test_everything(tmp_path):
    demo = make_n("demo", tmp_path)
    lines = demo.splitlines()
    torch = next(i for i, line in enumerate(lines) if "pip install" in line and "torch==" in line)
    package = next(i for i, line in enumerate(lines) if "pip install" in line and "-e " in line)
    assert torch < package
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in lines[torch] and "--no-deps" in lines[torch]
    assert '-e ".[demo]"' in lines[package] and ".[dev]" not in demo
    test = make_n("test", tmp_path)
    assert '-e ".[dev]"' in test and "whl/cpu" in test
    # TORCH_INDEX= : PyPI alone
    r = subprocess.run(["make", "-n", "demo", f"VENV={tmp_path / 'venv'}", "TORCH_INDEX="], cwd=ROOT, capture_output=True,
                       text=True, timeout=60, check=False)
    assert "extra-index-url" not in r.stdout


BLOCKER = """
import importlib.abc, sys
BLOCKED = set(sys.argv.pop(1).split(","))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name}: not installed by make demo")
sys.meta_path.insert(0, Block())
from disk.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_the_demo_commands_need_nothing_beyond_the_demo_extra(tmp_path):
    pytest.importorskip("av")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "server"), str(ROOT / "client")]), "OMP_NUM_THREADS": "1"}
    out = tmp_path / "demo"
    blocked = ",".join(NOT_FOR_THE_DEMO)
    r = subprocess.run([sys.executable, "-c", BLOCKER, blocked, "rollout", "--model", "tiny", "--steps", "2", "--diffusion-steps", "4",
                        "--seed", "1000001", "--out", str(out), "--trace", str(out / "trace.json")],
                       capture_output=True, text=True, env=env, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "trace.json").exists() and (out / "rollout.mp4").exists()
    r = subprocess.run([sys.executable, "-c", BLOCKER, blocked, "replay", str(out / "trace.json")],
                       capture_output=True, text=True, env=env, timeout=300, check=False)
    assert r.returncode == 0 and "replayed exactly" in r.stdout, r.stdout + r.stderr
