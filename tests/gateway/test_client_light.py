"""The client is its own light distribution: every disk_client module imports and works with the
server (``disk``) and torch unimportable, and its pyproject names neither."""

import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[2]

BLOCKED = r'''
import importlib, importlib.abc, json, pkgutil, sys, tempfile
from pathlib import Path


class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("disk", "torch"):
            raise ImportError(f"{name} is blocked: the client must not need it")


sys.meta_path.insert(0, Blocker())
import disk_client

names = [m.name for m in pkgutil.iter_modules(disk_client.__path__) if m.name != "__main__"]
for name in names:
    importlib.import_module("disk_client." + name)

import numpy as np
from disk_client import cli, outputs, protocol
from disk_client.step import Step, assemble_trace

# the wire: a Triton STEP document and a gateway frame event parse into the one Step type
event = protocol.StepEvent(step=0, batch=1, warmup=[3], theta=[0.01], beta=[0.2],
    seed_states=[{b: {"compute": 3, "skip": 1, "compute_ratio": 0.75, "safety_ratio": 0.5} for b in ("trajectory", "vision")}],
    evaluations={"trajectory": [3], "vision": [4]}, decisions={"trajectory": ["CCSC"], "vision": ["CCCC"]},
    gate_triggers=[1], trace={"config": {"gate": "none", "diffusion_steps": 4}, "step": {"step": 0, "warmup": 3,
    "branches": {b: {"decisions": ["compute"] * 4, "safety": [True] * 4} for b in ("trajectory", "vision")}}})
step = Step(np.zeros((1, 64, 128, 3), np.uint8), np.zeros((1, 15, 3), np.float32),
            protocol.StepEvent.model_validate_json(event.model_dump_json()))
assert step.event.evaluations["vision"] == [4] and assemble_trace([step])["config"]["gate"] == "none"
# the files of a rollout, figures and all
rec = cli.record([step, step], 0)
out = Path(tempfile.mkdtemp())
summary = {"config": rec["config"], **outputs.evaluation_summary(4, rec["evaluations"], {"total_s": [0.1, 0.2]})}
outputs.write_rollout_files(out, 0, np.stack(rec["frames"]), np.stack(rec["trajectories"]), rec["entries"], summary)
assert (out / "poses.json").exists() and (out / "trajectory.png").exists()
assert (out / "skip_patterns" / "step_000.png").exists()
# the command line parses (its flags derived from the wire models) and refuses a bad setting by name
help_text = cli.build_parser()._subparsers._group_actions[0].choices["rollout"].format_help()
assert "--theta" in help_text and "--diffusion-steps" in help_text
try:
    cli.main(["rollout", "--url", "http://127.0.0.1:9", "--steps", "1", "--theta", "-1", "--out", str(out / "x")])
except SystemExit as e:
    assert e.code == 2
assert not any(m.split(".")[0] in ("disk", "torch") for m in sys.modules), [m for m in sys.modules if m.startswith(("disk.", "torch"))]
print(json.dumps(sorted(names)))
'''


@pytest.mark.slow
def test_every_client_module_works_without_the_server_and_torch():
    p = subprocess.run([sys.executable, "-c", BLOCKED], capture_output=True, text=True, timeout=300,
                       env={"PYTHONPATH": str(ROOT / "client"), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"})
    assert p.returncode == 0, p.stderr[-3000:]
    names = set(eval(p.stdout.strip().splitlines()[-1]))
    assert {"protocol", "gateway", "triton", "cli", "step", "flags", "errors", "outputs", "viz"} <= names
    assert "--theta: Input should be greater than or equal to 0" in p.stderr


def test_the_client_distribution_names_neither_torch_nor_the_server():
    meta = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())["project"]
    deps = " ".join(meta["dependencies"] + sum(meta.get("optional-dependencies", {}).values(), []))
    assert meta["name"] == "disk-client" and "torch" not in deps and "disk-serve" not in deps
    assert "httpx-sse" in deps and "pydantic" in deps
    for path in (ROOT / "client" / "disk_client").glob("*.py"):  # no import of the server, anywhere
        text = path.read_text()
        assert "from disk." not in text and "import disk\n" not in text and "from disk " not in text, path
