"""The ``disk`` command line, run as a user runs it (a subprocess of the installed entry point)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


ENTRY = Path(sys.executable).parent / "disk"  # the installed console script (make test installs it)


def disk(*args, check=True):
    env = dict(os.environ, PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}")
    cmd = [str(ENTRY)] if ENTRY.exists() else [sys.executable, "-m", "disk.cli"]
    p = subprocess.run([*cmd, *args], capture_output=True, text=True, env=env, timeout=300)
    if check and p.returncode != 0:
        raise AssertionError(f"disk {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


def test_rollout_analytic_writes_everything_and_the_trace_replays(tmp_path):
    out = tmp_path / "run"
    trace = tmp_path / "trace.json"
    p = disk("rollout", "--steps", "3", "--seed", "4", "--model", "analytic", "--batch", "2", "--sample", "1",
             "--out", str(out), "--trace", str(trace))
    assert "network evaluations per rollout step" in p.stdout and "TrajDiT" in p.stdout and "VisDiT" in p.stdout
    assert "fewer" in p.stdout and "MST" in p.stdout
    assert sorted(x.name for x in (out / "frames").glob("*.png"))[:1] == ["frame_000.png"]
    assert len(list((out / "frames").glob("*.png"))) >= 3
    assert any((out / n).exists() for n in ("rollout.mp4", "rollout.gif"))
    assert len(list((out / "skip_patterns").glob("step_*.png"))) == 3
    assert (out / "trajectory.png").stat().st_size > 0
    poses = json.loads((out / "poses.json").read_text())
    assert poses["sample"] == 1 and len(poses["steps"]) == 3 and len(poses["steps"][0]["trajectory"]) == 15
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch"] == 2 and summary["config"]["policy"] == "disk"
    assert summary["mean_evaluations_per_step"]["vision"] < 100
    t = json.loads(trace.read_text())
    assert len(t["steps"]) == 3 and t["config"]["reuse"] == "hold"
    r = disk("replay", str(trace))
    assert "replayed exactly" in r.stdout
    # a stall (d = 0) after the warm-up: the replayed safety flag at the next step differs
    t["steps"][2]["branches"]["vision"]["diffs"][60] = 0.0
    trace.write_text(json.dumps(t))
    bad = disk("replay", str(trace), check=False)
    assert bad.returncode == 1 and "mismatch" in bad.stderr


def test_rollout_tiny_random_weights_warns_once(tmp_path):
    p = disk("rollout", "--steps", "1", "--seed", "0", "--diffusion-steps", "10", "--out", str(tmp_path / "t"),
             "--no-video")
    warnings = [l for l in p.stderr.splitlines() if "WARNING" in l]
    from disk.models.registry import packaged_checkpoint

    if packaged_checkpoint("tiny") is None:
        assert len(warnings) == 1 and "random weights" in warnings[0]
    else:
        assert warnings == []


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--theta", "-1"], "--theta"),
        (["--diffusion-steps", "0"], "--diffusion-steps"),
        (["--diffusion-steps", "5000"], "--diffusion-steps"),
        (["--warmup", "5000"], "--warmup"),
        (["--diffusion-steps", "10", "--warmup", "11"], "--warmup: must be <= diffusion_steps (10) (got 11)"),
        (["--theta", "inf"], "--theta"),
        (["--max-skips", "-2"], "--max-skips"),
        (["--eps", "nan"], "--eps"),
        (["--gamma", "-0.5"], "--gamma"),
        (["--lambda", "-1"], "--lambda"),
        (["--policy", "fast"], "--policy"),
        (["--reuse", "cubic"], "--reuse"),
        (["--gate", "both"], "--gate"),
        (["--uniform-steps", "101", "--policy", "uniform"], "--uniform-steps"),
        (["--batch", "0"], "--batch"),
        (["--batch", "2", "--sample", "2"], "--sample"),
        (["--steps", "0"], "--steps"),
        (["--steps", "100000"], "--steps"),
        (["--checkpoint", "/nonexistent/x.safetensors"], "--checkpoint"),
        (["--scenario", "moon"], "--scenario"),
    ],
)
def test_bad_arguments_exit_nonzero_naming_the_argument(tmp_path, args, needle):
    base = {"--steps": "1", "--seed": "0"}
    for flag in ("--steps",):
        if flag in args:
            base.pop(flag)
    argv = ["rollout", "--model", "analytic", "--out", str(tmp_path / "x")]
    if "--model" in args:
        argv = ["rollout", "--out", str(tmp_path / "x")]
    for k, v in base.items():
        argv += [k, v]
    p = disk(*argv, *args, check=False)
    assert p.returncode != 0
    assert needle in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("module, prog", [("disk", "disk"), ("disk_client", "disk-client")])
def test_python_m_and_version(module, prog):
    import subprocess
    import sys

    from disk import __version__

    p = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"{prog} {__version__}"


def test_every_command_is_listed_and_names_itself_in_its_help(capsys):
    """Issue 30: five of the commands were named only in the help's epilog, and ``disk train --help``
    called itself ``python -m disk.training.train``."""
    from disk.cli import DELEGATED, build_parser, main

    listed = build_parser().format_help()
    for name in ("rollout", "replay", "world", "triton", "serve", *DELEGATED):
        assert f"\n    {name} " in listed, name
    for name in DELEGATED:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: disk {name} "), name
