"""Tests of the neural world model (disk.models: layers, codec, MST, TrajDiT, VisDiT, checkpoints)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from disk.models.base import gather_cond
from disk.models.checkpoint import load_checkpoint, save_checkpoint
from disk.models.codec import ConvCodec, PatchCodec
from disk.models.config import CONFIGS, ModelConfig, get_config
from disk.models.mst import MST
from disk.models.neural import NeuralWorldModel, build_neural_model
from disk.models.trajdit import TrajDiT
from disk.models.visdit import VisDiT

TINY = get_config("tiny")


@pytest.fixture(scope="module")
def model() -> NeuralWorldModel:
    return build_neural_model("tiny", seed=0)


def _inputs(b: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    tok, ch = TINY.tokens, TINY.latent_channels
    latents = torch.randn(b, TINY.context_frames, tok, ch, generator=g)
    poses = torch.stack(
        (torch.rand(b, TINY.context_frames, generator=g) * 6.0,  # x forward [m]
         torch.randn(b, TINY.context_frames, generator=g) * 0.3,  # y lateral [m]
         torch.randn(b, TINY.context_frames, generator=g) * 2.0),  # yaw [deg]
        dim=-1,
    )
    x_traj = torch.randn(b, TINY.traj_len, 3, generator=g)
    x_vis = torch.randn(b, tok, ch, generator=g)
    t = torch.rand(b, generator=g)
    pose = torch.randn(b, 3, generator=g) * 0.3
    return latents, poses, x_traj, x_vis, t, pose


@pytest.mark.parametrize("b", [1, 3])
def test_tiny_shapes(model, b):
    latents, poses, x_traj, x_vis, t, pose = _inputs(b)
    cond = model.condition(latents, poses)
    assert set(cond) == {"ctx", "last", "prior"}
    assert cond["ctx"].shape == (b, 3 + TINY.tokens, TINY.mst_width)
    assert cond["last"].shape == (b, TINY.tokens, TINY.latent_channels)
    assert cond["prior"].shape == (b, TINY.traj_len, 3)
    assert cond["ctx"].dtype == torch.float32
    vt = model.trajectory_velocity(x_traj, t, cond)
    assert vt.shape == (b, TINY.traj_len, 3) and vt.dtype == torch.float32
    vv = model.vision_velocity(x_vis, t, cond, pose)
    assert vv.shape == (b, TINY.tokens, TINY.latent_channels) and vv.dtype == torch.float32
    assert model.vision_shape == (128, 16) and model.trajectory_shape == (15, 3)
    for v in (cond["ctx"], vt, vv):
        assert torch.isfinite(v).all() and v.abs().mean() > 1e-3


def test_shorter_context(model):
    latents, poses, *_ = _inputs(2)
    cond = model.condition(latents[:, -4:], poses[:, -4:])
    assert cond["ctx"].shape == (2, 3 + TINY.tokens, TINY.mst_width)
    with pytest.raises(ValueError):
        model.condition(latents[:, :0], poses[:, :0])


def test_sub_batch_consistency(model):
    latents, poses, x_traj, x_vis, t, pose = _inputs(3, seed=2)
    idx = torch.tensor([0, 2])
    cond = model.condition(latents, poses)
    cond_sub = model.condition(latents[idx], poses[idx])
    torch.testing.assert_close(cond_sub["ctx"], cond["ctx"][idx], atol=1e-5, rtol=0)
    g = gather_cond(cond, idx)
    vt = model.trajectory_velocity(x_traj, t, cond)
    vt_sub = model.trajectory_velocity(x_traj[idx], t[idx], g)
    torch.testing.assert_close(vt_sub, vt[idx], atol=1e-5, rtol=0)
    vv = model.vision_velocity(x_vis, t, cond, pose)
    vv_sub = model.vision_velocity(x_vis[idx], t[idx], g, pose[idx])
    torch.testing.assert_close(vv_sub, vv[idx], atol=1e-5, rtol=0)


def test_codec_round_trip():
    codec = PatchCodec((64, 128), 8)
    assert codec.grid == (8, 16) and codec.tokens == 128 and codec.channels == 192
    frames = torch.rand(3, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    lat = codec.encode(frames)
    assert lat.shape == (3, 128, 192)
    assert lat.min() >= -1.0 and lat.max() <= 1.0
    torch.testing.assert_close(codec.decode(lat), frames, atol=1e-6, rtol=0)
    # a token is one patch: token (r, c) of frame 0 holds pixels [8r:8r+8, 8c:8c+8]
    r, c = 3, 5
    patch = frames[0, :, 8 * r:8 * r + 8, 8 * c:8 * c + 8].reshape(-1)
    torch.testing.assert_close(lat[0, r * 16 + c], patch * 2 - 1)
    assert codec.decode(torch.full((1, 128, 192), 5.0)).max() == 1.0
    with pytest.raises(ValueError):
        codec.encode(torch.rand(1, 3, 64, 64))


def test_conv_codec_shapes_and_normalisation():
    codec = ConvCodec((64, 128), 8, 16, (32, 64, 128, 128))
    assert codec.grid == (8, 16) and codec.tokens == 128 and codec.channels == 16
    frames = torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    lat = codec.encode(frames)
    assert lat.shape == (2, 128, 16) and lat.dtype == torch.float32
    out = codec.decode(lat)
    assert out.shape == frames.shape and out.min() >= 0.0 and out.max() <= 1.0
    # token (r, c) is the latent map's cell (r, c); the per-channel normalisation is inverted
    with torch.no_grad():
        z = codec.net.encode_raw(frames)
        codec.net.mean.fill_(0.5)
        codec.net.std.fill_(2.0)
    lat2 = codec.encode(frames)
    torch.testing.assert_close(lat2[0, 3 * 16 + 5], (z[0, :, 3, 5] - 0.5) / 2.0, atol=1e-5, rtol=0)
    torch.testing.assert_close(codec.from_tokens(lat2), z, atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        codec.encode(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError):
        codec.decode(torch.zeros(1, 128, 192))
    with pytest.raises(ValueError, match="downsampling"):
        ConvCodec((64, 128), 8, 16, (32, 64, 128))


def test_zero_correction_gives_the_baselines(model):
    """With the heads' last layers zeroed, VisDiT's data is the last context latent and TrajDiT's
    the constant-velocity extrapolation of the last motion: the two baselines the model starts from."""
    from disk.models.poses import constant_velocity_poses, normalize_poses
    from disk.training.evaluate import constant_velocity
    from disk.training.objective import zero_init_outputs

    m = build_neural_model("tiny", seed=5)
    zero_init_outputs(m)
    latents, poses, x_traj, x_vis, t, pose = _inputs(2, seed=6)
    cond = m.condition(latents, poses)
    one_minus_t = (1 - t)[:, None, None]
    torch.testing.assert_close(x_vis + one_minus_t * m.vision_velocity(x_vis, t, cond, pose),
                               latents[:, -1], atol=1e-4, rtol=0)
    prior = normalize_poses(constant_velocity_poses(poses[:, -1], TINY.traj_len))
    torch.testing.assert_close(x_traj + one_minus_t * m.trajectory_velocity(x_traj, t, cond),
                               prior, atol=1e-4, rtol=0)
    cv = constant_velocity(poses[:, -1].numpy(), TINY.traj_len)
    np.testing.assert_allclose(constant_velocity_poses(poses[:, -1], TINY.traj_len).numpy(), cv,
                               atol=1e-3)


def test_output_depends_on_x_t_and_pose(model):
    latents, poses, x_traj, x_vis, t, pose = _inputs(1, seed=3)
    cond = model.condition(latents, poses)
    t0, t1 = torch.tensor([0.1]), torch.tensor([0.9])
    vv = model.vision_velocity(x_vis, t0, cond, pose)
    assert (vv - model.vision_velocity(x_vis, t1, cond, pose)).abs().mean() > 1e-3
    assert (vv - model.vision_velocity(x_vis, t0, cond, pose + 0.2)).abs().mean() > 1e-3
    assert (vv - model.vision_velocity(x_vis + 0.5, t0, cond, pose)).abs().mean() > 1e-3
    vt = model.trajectory_velocity(x_traj, t0, cond)
    assert (vt - model.trajectory_velocity(x_traj, t1, cond)).abs().mean() > 1e-3
    assert (vt - model.trajectory_velocity(x_traj + 0.5, t0, cond)).abs().mean() > 1e-3
    # the context matters too (latents and poses of the window)
    cond2 = model.condition(latents, poses + torch.tensor([1.0, 0.5, 3.0]))
    assert (cond2["ctx"] - cond["ctx"]).abs().mean() > 1e-3


def test_checkpoint_round_trip(model, tmp_path):
    path = tmp_path / "tiny.safetensors"
    save_checkpoint(model, path)
    loaded = load_checkpoint(path, "cpu")
    assert loaded.config == model.config and loaded.name == model.name
    latents, poses, x_traj, x_vis, t, pose = _inputs(2, seed=4)
    c1, c2 = model.condition(latents, poses), loaded.condition(latents, poses)
    assert torch.equal(c1["ctx"], c2["ctx"])
    assert torch.equal(model.trajectory_velocity(x_traj, t, c1), loaded.trajectory_velocity(x_traj, t, c2))
    assert torch.equal(model.vision_velocity(x_vis, t, c1, pose), loaded.vision_velocity(x_vis, t, c2, pose))


def test_checkpoint_errors(model, tmp_path):
    from safetensors.torch import save_file

    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.safetensors")
    bad = tmp_path / "garbage.safetensors"
    bad.write_bytes(b"not a safetensors file at all")
    with pytest.raises(ValueError, match="safetensors"):
        load_checkpoint(bad)
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    meta = {"format": "disk-neural-v1", "config": model.config.to_json()}
    no_meta = tmp_path / "nometa.safetensors"
    save_file(sd, str(no_meta))
    with pytest.raises(ValueError, match="config"):
        load_checkpoint(no_meta)
    missing = tmp_path / "missing.safetensors"
    save_file({k: v for k, v in sd.items() if k != "vis.img_in.weight"}, str(missing), metadata=meta)
    with pytest.raises(ValueError, match="missing"):
        load_checkpoint(missing)
    shape = tmp_path / "shape.safetensors"
    save_file({**sd, "vis.img_in.bias": torch.zeros(7)}, str(shape), metadata=meta)
    with pytest.raises(ValueError, match="shape"):
        load_checkpoint(shape)


def test_build_determinism():
    torch.manual_seed(123)
    before = torch.rand(1)
    a = build_neural_model("tiny", seed=7)
    torch.manual_seed(123)
    b = build_neural_model("tiny", seed=7)
    assert torch.equal(torch.rand(1), before)  # the global RNG is left alone
    c = build_neural_model("tiny", seed=8)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_config_json_round_trip():
    for cfg in CONFIGS.values():
        assert ModelConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError):
        get_config("nope")


def test_mst_block_is_causal_in_time():
    from disk.models.mst import MSTBlock

    torch.manual_seed(0)
    blk = MSTBlock(32, 1, 4.0).eval()  # head dim 32, as the tiny MST rope
    mst = MST(TINY)
    rope = mst.rope(torch.device("cpu"))
    x = torch.randn(2, 4, 3 + TINY.tokens, 32)
    y = blk(x, rope)
    x2 = x.clone()
    x2[:, -1] += 1.0  # change the last frame only
    y2 = blk(x2, rope)
    torch.testing.assert_close(y2[:, :-1], y[:, :-1])
    assert (y2[:, -1] - y[:, -1]).abs().mean() > 1e-3
    # the last-frame-only shortcut of the last block gives the same last frame
    torch.testing.assert_close(blk(x, rope, last_only=True)[:, 0], y[:, -1], atol=1e-6, rtol=0)


def test_frame_spec_reads_the_sizes_without_building_the_model(tmp_path):
    from disk.models.config import get_config
    from disk.models.registry import frame_spec

    assert frame_spec("epona") == ((512, 1024), 10)
    assert frame_spec("analytic") == ((64, 128), 10)
    small = NeuralWorldModel(dataclasses.replace(get_config("tiny"), context_frames=4), "cpu")
    save_checkpoint(small, tmp_path / "m.safetensors")
    assert frame_spec("tiny", tmp_path / "m.safetensors") == ((64, 128), 4)
    (tmp_path / "bad.safetensors").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        frame_spec("tiny", tmp_path / "bad.safetensors")
    with pytest.raises(ValueError, match="model must be one of"):
        frame_spec("huge")
