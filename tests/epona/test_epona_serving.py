"""Epona served: a checkpoint folder (ours, random weights at the reduced width) rolls out with
``disk rollout --checkpoint``, through a real Triton server (the embedded engine's decisions and values) and
through the gateway, embedded and in front of Triton."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from disk.models import load_world_model
from disk.models.epona.checkpoint import save_epona_checkpoint
from disk.models.epona.config import SMALL
from disk.models.epona.model import EponaWorldModel, build_epona_model
from disk.orchestration import RolloutEngine
from disk.settings import Settings
from disk.world import Scene
from disk_client.protocol import DiskConfig

SETTINGS = {"diffusion_steps": 10}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("epona-small")
    save_epona_checkpoint(build_epona_model(SMALL, seed=7), d)
    return d


def embedded(ckpt, seed, steps, config):
    model = load_world_model("epona", checkpoint=ckpt).model
    t = model.context_frames
    frames, poses = Scene(seed, image_size=model.codec.image_size).context(index=t - 1, frames=t)
    engine = RolloutEngine(model)
    state = engine.start(torch.from_numpy(frames)[None], torch.from_numpy(poses)[None], [seed])
    return engine.run(state, config, steps)


@pytest.mark.slow
def test_disk_rollout_takes_the_checkpoint_folder(ckpt, tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "disk.cli", "rollout", "--checkpoint", str(ckpt), "--steps", "2",
                        "--seed", "3", "--diffusion-steps", "10", "--out", str(out), "--no-video"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "peak memory" in p.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rollout_steps"] == 2 and not summary["random_weights"]
    assert len(list((out / "frames").glob("*.png"))) == 2


@pytest.mark.triton
@pytest.mark.slow
def test_triton_streams_equal_the_embedded_engine(ckpt, tmp_path):
    pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
    from disk.triton.launcher import TritonServer
    from disk_client.triton import stream_rollout

    server = TritonServer.on_free_ports(log_file=tmp_path / "triton.log", env={
        "DISK_MODEL": "epona", "DISK_CHECKPOINT": str(ckpt)}).start(timeout=180)
    try:
        remote = list(stream_rollout(server.grpc_url, {"steps": 2, "seed": 3, **SETTINGS}))
    finally:
        server.stop()
    local = embedded(ckpt, 3, 2, DiskConfig(**SETTINGS))
    for r, e in zip(remote, local, strict=True):
        for b in ("trajectory", "vision"):
            assert r.event.decisions[b] == ["".join("C" if m else "S" for m in col)
                                              for col in e.records[b].decisions.T.tolist()]
        # the same decisions; values equal up to float rounding (Triton's model processes run one
        # torch thread, the embedded engine the default count: sums are ordered differently)
        np.testing.assert_allclose(r.trajectory, e.trajectory.numpy(), rtol=1e-5, atol=1e-5)
        assert np.abs(r.frames.astype(int) - e.frames.numpy().astype(int)).max() <= 1


def test_the_gateway_serves_the_checkpoint(ckpt):
    pytest.importorskip("fastapi")
    import httpx

    from disk.gateway.server import build_app
    from gateway_server import Gateway

    app = build_app(Settings(model="epona", checkpoint=str(ckpt), backend="embedded"))
    with Gateway(app) as g:
        r = httpx.post(f"{g.url}/v1/rollouts", json={"steps": 1, "seed": 3, "stream": False, "disk": SETTINGS},
                       timeout=120)
    assert r.status_code == 200, r.text
    body = r.json()
    local = embedded(ckpt, 3, 1, DiskConfig(**SETTINGS))[0]
    assert np.allclose(np.array(body["steps"][0]["trajectory"]), local.trajectory[0].numpy(), atol=1e-6)


def test_meta_sizes_of_the_full_model():
    m = EponaWorldModel(None, "meta")
    counts = m.parameter_counts()
    assert abs(counts["model"] - 1.3e9) < 0.15e9 and abs(counts["dit"] - 1.2e9) < 0.15e9
    assert abs(counts["traj_dit"] - 50e6) < 10e6 and abs(counts["vae"] - 323.6e6) < 1e6
    assert m.vision_shape == (512, 32) and m.codec.grid == (16, 32) and m.context_frames == 10


def test_model_configs_parse_and_the_gpu_warmup_has_epona_shapes():
    pytest.importorskip("tritonclient.grpc")
    from pathlib import Path

    from google.protobuf import text_format
    from tritonclient.grpc import model_config_pb2

    from disk.models.epona.config import EponaConfig

    e = EponaConfig()
    cond = e.total_token_size * e.n_embd
    want = {
        "mst": {"LATENTS": [e.condition_frames, e.img_token_size, e.vae_emb_dim], "POSES": [e.condition_frames, 3]},
        "trajdit": {"X": [e.traj_len, 3], "T": [1], "COND": [cond]},
        "visdit": {"X": [e.img_token_size, e.vae_emb_dim], "T": [1], "COND": [cond], "POSE": [3]},
    }
    repo = Path(__file__).resolve().parents[2] / "model_repository"
    for path in sorted(repo.glob("*/config.pbtxt")) + sorted(repo.glob("*/configs/*.pbtxt")):
        cfg = text_format.Parse(path.read_text(), model_config_pb2.ModelConfig())
        assert cfg.name == path.parts[len(repo.parts)], path
    for name, inputs in want.items():
        cfg = text_format.Parse((repo / name / "configs" / "gpu.pbtxt").read_text(), model_config_pb2.ModelConfig())
        (warmup,) = cfg.model_warmup
        assert {k: list(v.dims) for k, v in warmup.inputs.items()} == inputs
        # not in the warm-up (an evaluation): the COND cache key and a whole branch's sampling inputs
        # (and a sampling's cancel ticket, TICKET / CANCEL)
        declared = {i.name for i in cfg.input} - {
            "CKEY", "SAMPLER", "GRID", "WARMUP", "THETA", "THREADS", "FORCE", "TICKET", "CANCEL"
        }
        assert set(inputs) == declared
