"""Our MST (:class:`disk.models.epona.stt.EponaSTT`) and pose tokenizer against Epona's own code.

The reference ``SpatialTemporalTransformer`` is built at a reduced width with random weights, its
state dict loaded into ours with ``strict=True``, and both run on the same inputs (float32, CPU).
"""

from __future__ import annotations

import contextlib
import types

import pytest
import torch

from disk.models.epona import tokens
from disk.models.epona.config import EponaConfig
from disk.models.epona.stt import EponaSTT, epona_rope
from epona_ref import no_cuda, reference

torch.set_num_threads(1)

TOL = dict(rtol=1e-5, atol=1e-5)


def small_config(condition_frames: int = 10) -> EponaConfig:
    # latent grid 4 x 8 (image 128 x 256 at downsample 32), 2 MST blocks of width 64, 4 heads
    return EponaConfig(image_size=(128, 256), condition_frames=condition_frames, n_layer=(2, 1, 1),
                       n_head=4, n_embd=64, n_embd_dit=64, n_head_dit=4, axes_dim_dit=(4, 6, 6),
                       n_embd_dit_traj=32, n_head_dit_traj=2, axes_dim_dit_traj=(4, 6, 6))


def reference_stt(cfg: EponaConfig, seed: int = 0):
    """Epona's STT built as ``TrainTransformersDiT`` builds it, with random weights (seeded), in
    eval mode. Weights are redrawn larger than Epona's init (std 0.02) and the LayerNorm affines
    perturbed, so that attention patterns and every parameter matter."""
    stt = reference("models.stt")
    h, w = cfg.latent_hw
    sizes = {"img_tokens_size": cfg.img_token_size, "pose_tokens_size": cfg.pose_token_size,
             "yaw_token_size": cfg.yaw_token_size, "total_tokens_size": cfg.total_token_size}
    with no_cuda(), contextlib.redirect_stdout(None):
        ref = stt.SpatialTemporalTransformer(
            block_size=cfg.condition_frames * cfg.total_token_size, n_layer=list(cfg.n_layer),
            n_head=cfg.n_head, n_embd=cfg.n_embd, pose_x_vocab_size=cfg.pose_x_vocab_size,
            pose_y_vocab_size=cfg.pose_y_vocab_size, yaw_vocab_size=cfg.yaw_vocab_size,
            latent_size=(h, w), local_rank=0, condition_frames=cfg.condition_frames,
            token_size_dict=sizes, vae_emb_dim=cfg.vae_emb_dim, temporal_block=cfg.block_size)
    return randomize(ref, seed).eval()


def randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name == "time_emb":
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            elif p.dim() == 2:
                p.copy_(torch.randn(p.shape, generator=g) / p.shape[1] ** 0.5)
            elif name.endswith("weight"):
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return module


def ours_from(ref, cfg: EponaConfig) -> EponaSTT:
    model = EponaSTT(cfg)
    model.load_state_dict(ref.state_dict(), strict=True)
    return model.eval()


def random_inputs(cfg: EponaConfig, b: int = 2, frames: int = None, seed: int = 1):
    """Latents ``[b, F, L, C]`` and the indices of random physical motions ``[b, F+1, 2|1]``
    (a few beyond the tokenizer's ranges, which saturate)."""
    g = torch.Generator().manual_seed(seed)
    f = cfg.condition_frames if frames is None else frames
    latents = torch.randn(b, f, cfg.img_token_size, cfg.vae_emb_dim, generator=g)
    xy = torch.stack((torch.rand(b, f + 1, generator=g) * 9 - 0.5,
                      torch.rand(b, f + 1, generator=g) * 1.2 - 0.6), dim=-1)
    yaw = torch.rand(b, f + 1, 1, generator=g) * 18 - 9
    pose = tokens.poses_to_indices(xy, cfg.pose_x_vocab_size, cfg.pose_y_vocab_size)
    yaw = tokens.yaws_to_indices(yaw, cfg.yaw_vocab_size)
    return latents, pose, yaw


@pytest.fixture(scope="module")
def model():
    """Ours alone, seeded random weights (for the tests that need no reference)."""
    cfg = small_config()
    return cfg, randomize(EponaSTT(cfg), seed=2).eval()


@pytest.fixture(scope="module")
def pair():
    cfg = small_config()
    ref = reference_stt(cfg)
    return cfg, ref, ours_from(ref, cfg)


# -- the transformer ------------------------------------------------------------------------------
def test_state_dict_matches_reference_at_full_size():
    """Keys (in order) and shapes of the nuPlan-sized STT, both built on the meta device."""
    cfg = EponaConfig()
    with torch.device("meta"):
        ref_sd = reference_stt_meta(cfg).state_dict()
        ours_sd = EponaSTT(cfg).state_dict()
    assert list(ours_sd) == list(ref_sd)
    assert {k: tuple(v.shape) for k, v in ours_sd.items()} == {k: tuple(v.shape) for k, v in ref_sd.items()}
    assert len(ours_sd) == 1 + 4 * 4 + 12 * 2 * 14  # time_emb, 4 projectors, 12 blocks x 2 sub-blocks
    n = sum(v.numel() for v in ours_sd.values())
    assert 1.2e9 < n < 1.4e9  # Epona's MST is ~1.3B parameters


def reference_stt_meta(cfg: EponaConfig):
    stt = reference("models.stt")
    sizes = {"img_tokens_size": cfg.img_token_size, "pose_tokens_size": cfg.pose_token_size,
             "yaw_token_size": cfg.yaw_token_size, "total_tokens_size": cfg.total_token_size}
    with no_cuda(), contextlib.redirect_stdout(None):
        return stt.SpatialTemporalTransformer(
            block_size=cfg.condition_frames * cfg.total_token_size, n_layer=list(cfg.n_layer),
            n_head=cfg.n_head, n_embd=cfg.n_embd, pose_x_vocab_size=cfg.pose_x_vocab_size,
            pose_y_vocab_size=cfg.pose_y_vocab_size, yaw_vocab_size=cfg.yaw_vocab_size,
            latent_size=cfg.latent_hw, condition_frames=cfg.condition_frames, token_size_dict=sizes,
            vae_emb_dim=cfg.vae_emb_dim, temporal_block=cfg.block_size)


@pytest.mark.parametrize("sample_last", [True, False])
def test_evaluate_matches_reference(pair, sample_last):
    cfg, ref, ours = pair
    latents, pose, yaw = random_inputs(cfg)
    with no_cuda():
        ref_feat, ref_pose = ref.evaluate(latents, pose, yaw, sample_last=sample_last)
    feat, pose_emb = ours.evaluate(latents, pose, yaw, sample_last=sample_last)
    b, f = latents.shape[:2]
    rows = b if sample_last else b * f
    assert feat.shape == (rows, cfg.total_token_size, cfg.n_embd) == ref_feat.shape
    assert pose_emb.shape == (rows, 3 * cfg.n_embd) == ref_pose.shape
    torch.testing.assert_close(feat, ref_feat, **TOL)
    torch.testing.assert_close(pose_emb, ref_pose, **TOL)


def test_evaluate_matches_reference_with_fewer_condition_frames():
    cfg = small_config(condition_frames=3)
    ref = reference_stt(cfg, seed=5)
    ours = ours_from(ref, cfg)
    latents, pose, yaw = random_inputs(cfg, b=3, seed=6)
    with no_cuda():
        ref_feat, ref_pose = ref.evaluate(latents, pose, yaw)
    feat, pose_emb = ours.evaluate(latents, pose, yaw)
    torch.testing.assert_close(feat, ref_feat, **TOL)
    torch.testing.assert_close(pose_emb, ref_pose, **TOL)


@pytest.mark.parametrize("k", [1, 4])
def test_shorter_window_is_the_reference_prefix(pair, k):
    """``F = k < condition_frames`` frames give what the reference gives for frame ``k - 1`` of a
    full window (causal time attention, time embedding from frame 0)."""
    cfg, ref, ours = pair
    latents, pose, yaw = random_inputs(cfg, seed=3)
    b, f = latents.shape[:2]
    with no_cuda():
        ref_feat, ref_pose = ref.evaluate(latents, pose, yaw, sample_last=False)
    feat, pose_emb = ours.evaluate(latents[:, :k], pose[:, :k + 1], yaw[:, :k + 1])
    torch.testing.assert_close(feat, ref_feat.reshape(b, f, *ref_feat.shape[1:])[:, k - 1], **TOL)
    torch.testing.assert_close(pose_emb, ref_pose.reshape(b, f, -1)[:, k - 1], **TOL)


def test_get_pose_emb_matches_reference(pair):
    cfg, ref, ours = pair
    _, pose, yaw = random_inputs(cfg, b=3, seed=4)
    for p, y in ((pose[:, :1], yaw[:, :1]), (pose, yaw)):
        with no_cuda():
            expected = ref.get_pose_emb(p, y)
        got = ours.get_pose_emb(p, y)
        assert got.shape == (p.shape[0] * p.shape[1], 3 * cfg.n_embd)
        torch.testing.assert_close(got, expected, **TOL)


def test_rope_layout_is_epona_s(pair):
    """Epona's RoPE positions (``t % h``, ``t // h``) are not the row-major (row, column) ones, and
    the equivalence depends on it: with a row-major table the outputs differ."""
    cfg, ref, ours = pair
    h, w = cfg.latent_hw
    d = ours.head_dim
    cos, sin = epona_rope(h, w, d)
    assert cos.shape == sin.shape == (h * w, d // 2)
    # token h (row 0, column h) turns like position (0, 1) on Epona's table
    freqs = 1.0 / 1000.0 ** (torch.arange(d // 4).float() * 4 / d)
    torch.testing.assert_close(cos[h], torch.cat((torch.ones(d // 4), torch.cos(freqs))))
    latents, pose, yaw = random_inputs(cfg, seed=7)
    feat, _ = ours.evaluate(latents, pose, yaw)
    other = ours_from(ref, cfg)
    cos_rm, sin_rm = other.rope(torch.device("cpu"))
    t = torch.arange(h * w)
    ang = torch.cat(((t // w).float()[:, None] * freqs, (t % w).float()[:, None] * freqs), dim=-1)
    p = ours.prefix_tokens
    cos_rm[p:], sin_rm[p:] = torch.cos(ang), torch.sin(ang)  # the cached table, edited in place
    feat_rm, _ = other.evaluate(latents, pose, yaw)
    assert not torch.allclose(feat_rm, feat, rtol=1e-3, atol=1e-3)


def test_every_input_matters(model):
    """The last frame's features depend on the first frame's latents and on the last context
    pose; ``pose_emb`` depends on the target pose only."""
    cfg, ours = model
    latents, pose, yaw = random_inputs(cfg, seed=8)
    feat, pose_emb = ours.evaluate(latents, pose, yaw)
    lat2 = latents.clone()
    lat2[:, 0] += 1
    pose2 = pose.clone()
    pose2[:, -2, 0] += 3
    yaw2 = yaw.clone()
    yaw2[:, -1] += 5
    f1, e1 = ours.evaluate(lat2, pose, yaw)
    f2, e2 = ours.evaluate(latents, pose2, yaw)
    f3, e3 = ours.evaluate(latents, pose, yaw2)
    assert not torch.allclose(f1, feat, atol=1e-4) and torch.equal(e1, pose_emb)
    assert not torch.allclose(f2, feat, atol=1e-4) and torch.equal(e2, pose_emb)
    torch.testing.assert_close(f3, feat, rtol=0, atol=0)
    assert not torch.allclose(e3, pose_emb, atol=1e-4)


def test_runs_under_bf16_autocast(model):
    cfg, ours = model
    latents, pose, yaw = random_inputs(cfg, seed=9)
    feat32, emb32 = ours.evaluate(latents, pose, yaw)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        feat16, emb16 = ours.evaluate(latents, pose, yaw)
    assert feat16.shape == feat32.shape and emb16.shape == emb32.shape
    assert torch.isfinite(feat16).all() and torch.isfinite(emb16).all()
    torch.testing.assert_close(feat16.float(), feat32, rtol=0.1, atol=0.15)
    torch.testing.assert_close(emb16.float(), emb32, rtol=0.1, atol=0.15)


def test_strict_load_rejects_missing_misshaped_and_unexpected_keys(model):
    cfg, ours = model
    sd = ours.state_dict()
    EponaSTT(cfg).load_state_dict(sd, strict=True)
    missing = dict(sd)
    del missing["causal_time_space_blocks.1.space_block.attn.q_norm.weight"]
    with pytest.raises(RuntimeError, match="Missing key"):
        EponaSTT(cfg).load_state_dict(missing, strict=True)
    misshaped = dict(sd)
    misshaped["time_emb"] = torch.zeros(49, cfg.n_embd)
    with pytest.raises(RuntimeError, match="size mismatch"):
        EponaSTT(cfg).load_state_dict(misshaped, strict=True)
    unexpected = dict(sd, **{"causal_time_space_blocks.2.space_block.ln1.weight": torch.ones(cfg.n_embd)})
    with pytest.raises(RuntimeError, match="Unexpected key"):
        EponaSTT(cfg).load_state_dict(unexpected, strict=True)
    wider = small_config()
    wider = EponaConfig(**{**wider.to_dict(), "n_embd": 128, "n_head": 4})
    with pytest.raises(RuntimeError, match="size mismatch"):
        EponaSTT(wider).load_state_dict(sd, strict=True)


def test_bad_inputs_name_the_field(model):
    cfg, ours = model
    latents, pose, yaw = random_inputs(cfg)
    with pytest.raises(ValueError, match="condition_frames = 10"):
        ours.evaluate(torch.cat((latents, latents[:, :1]), 1), torch.cat((pose, pose[:, :1]), 1),
                      torch.cat((yaw, yaw[:, :1]), 1))
    with pytest.raises(ValueError, match="pose_indices"):
        ours.evaluate(latents, pose[:, :-1], yaw[:, :-1])
    with pytest.raises(ValueError, match="yaw_indices"):
        ours.evaluate(latents, pose, yaw[..., 0])
    with pytest.raises(ValueError, match="32 tokens of 32 channels"):
        ours.evaluate(latents[:, :, :-1], pose, yaw)
    with pytest.raises(ValueError, match="block_size"):
        EponaSTT(EponaConfig(**{**cfg.to_dict(), "block_size": 2}))


# -- the tokenizer --------------------------------------------------------------------------------
def _tokenizer_inputs():
    g = torch.Generator().manual_seed(11)
    xy = torch.stack((torch.rand(4, 50, generator=g) * 12 - 2, torch.rand(4, 50, generator=g) * 3 - 1.5), -1)
    yaw = torch.rand(4, 50, 1, generator=g) * 30 - 15
    # boundaries and beyond: x 0 and 8 m, y at its half-bin-shifted ends, yaw at +-8 degrees
    edges_xy = torch.tensor([[[0.0, -0.5], [8.0, 0.5], [-1e-6, -0.5 + 1 / 256], [8.0001, 0.5 + 1 / 256],
                              [1e3, -1e3], [-1e3, 1e3], [4.0, 0.0], [0.0625, 1 / 128]]])
    edges_yaw = torch.tensor([[[-8.0], [8.0], [-8 + 1 / 64], [8 + 1 / 64], [0.0], [-1e3], [1e3], [1 / 32]]])
    return xy, yaw, edges_xy, edges_yaw


@pytest.mark.parametrize("vocab", [(128, 128, 512), (512, 256, 64)])
def test_tokenizer_equals_reference(vocab):
    ref = reference("models.modules.tokenizer")
    xv, yv, yawv = vocab
    xy, yaw, edges_xy, edges_yaw = _tokenizer_inputs()
    for p in (xy, edges_xy, xy.double()):
        got = tokens.poses_to_indices(p, xv, yv)
        assert got.dtype == torch.float32 and got.shape == p.shape
        assert torch.equal(got, ref.poses_to_indices(p, xv, yv))
    for y in (yaw, edges_yaw, yaw.double()):
        got = tokens.yaws_to_indices(y, yawv)
        assert got.dtype == torch.float32 and got.shape == y.shape
        assert torch.equal(got, ref.yaws_to_indices(y, yawv))
    # saturation at the ends, as Epona
    e = tokens.poses_to_indices(edges_xy, xv, yv)
    assert e[0, 4].tolist() == [xv, 0] and e[0, 5].tolist() == [0, yv]
    assert tokens.yaws_to_indices(edges_yaw, yawv)[0, 5:7, 0].tolist() == [0, yawv]


def test_tokenizer_accepts_any_leading_shape_and_rejects_bad_last_axis():
    p = torch.tensor([[1.0, 0.1], [2.0, -0.2]])
    assert torch.equal(tokens.poses_to_indices(p), tokens.poses_to_indices(p[None])[0])
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        tokens.poses_to_indices(torch.zeros(2, 3))


def test_traj_normalisation_equals_reference_and_keeps_input():
    model = reference("models.model")
    cfg = EponaConfig()
    epona = types.SimpleNamespace(pose_x_bound=cfg.pose_x_bound, pose_y_bound=cfg.pose_y_bound,
                                  yaw_bound=cfg.yaw_bound)
    g = torch.Generator().manual_seed(12)
    traj = torch.randn(3, 15, 3, generator=g) * torch.tensor([20.0, 3.0, 10.0])
    before = traj.clone()
    norm = tokens.normalize_traj(traj, cfg)
    assert torch.equal(traj, before)  # not modified in place (Epona's methods are)
    assert torch.equal(norm, model.TrainTransformersDiT.normalize_traj(epona, traj.clone()))
    norm_before = norm.clone()
    back = tokens.denormalize_traj(norm, cfg)
    assert torch.equal(norm, norm_before)
    assert torch.equal(back, model.TrainTransformersDiT.denormalize_traj(epona, norm.clone()))
    torch.testing.assert_close(back, traj, rtol=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="x, y, yaw"):
        tokens.normalize_traj(torch.zeros(2, 2), cfg)
