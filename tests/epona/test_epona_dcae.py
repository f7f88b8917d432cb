"""Our Epona DC-AE against Epona's own (``models.modules.dcae`` of the reference), at a reduced width.

The reference is built with the f32c32-mix-1.0 structure (six stages, the same block types, norms
and activations) at widths 8..64 and one block per stage, with Epona's temporal blocks (full size:
they are 32 wide), every parameter and batch-norm statistic drawn at random (the temporal blocks
are zero-initialised by Epona, an identity, so they are drawn too). Its state dict loads strictly
into ours; encode, decode and window decoding agree to 1e-5 relative on a 64 x 128 frame (float32,
CPU), where the convolutional attention takes both of its forms (linear above 32 pixels, quadratic
at or below).

Epona's ``trms2d`` norm is a fused Triton kernel that only runs on CUDA; on the CPU the reference's
norm is replaced, within these tests, by the kernel's arithmetic written out in torch (float32
mean of squares over the channels, ``x * rsqrt(ms + eps) * weight + bias``, cast back).
"""

from __future__ import annotations

import types

import pytest
import torch

from disk.models.epona.config import EponaConfig
from disk.models.epona.dcae import (
    EponaDCAE,
    EponaDCAECodec,
    dcae_architecture,
    load_dcae_state_dict,
)
from disk.models.epona.dcae_blocks import RMSNorm2d
from epona_ref import no_cuda, reference

WIDTHS = (8, 16, 32, 32, 64, 64)
ENC_DEPTHS = (0, 1, 1, 1, 1, 1)
DEC_DEPTHS = (0, 1, 2, 1, 1, 1)
IMAGE = (64, 128)
LATENT_HW = (2, 4)
FRAMES = 6
RTOL = 1e-5


def _kernel_rms_norm_2d(self, x):
    """What ``_rms_norm_2d_fwd_fused`` computes, per pixel over the channels."""
    xf = x.float()
    rrms = 1.0 / torch.sqrt(xf.pow(2).sum(dim=1, keepdim=True) / x.shape[1] + self.eps)
    y = xf * rrms * self.weight.float().view(1, -1, 1, 1) + self.bias.float().view(1, -1, 1, 1)
    return y.to(x.dtype)


@pytest.fixture(scope="module")
def ref():
    torch.set_num_threads(1)
    mod = reference("models.modules.dcae")
    norm = reference("models.modules.dcae_layers.norm")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(norm.TritonRMSNorm2d, "forward", _kernel_rms_norm_2d)
        yield mod


def _randomise(net: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if p.dim() == 1:  # norm weights (around 1) and biases
                base = 1.0 if name.endswith("weight") else 0.0
                p.copy_(base + 0.2 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(torch.randn(p.shape, generator=g) / p[0].numel() ** 0.5)
        for name, b in net.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.1 * torch.randn(b.shape, generator=g))
            elif name.endswith("running_var"):
                b.copy_(0.5 + torch.rand(b.shape, generator=g))


def build_reference(
    ref, *, decoder_temporal: bool = True, seed: int = 0, latent_hw=LATENT_HW, encoder_temporal: bool = False
):
    cfg = ref.dc_ae_f32c32(
        "dc-ae-f32c32-mix-1.0",
        add_encoder_temporal=encoder_temporal,
        add_decoder_temporal=decoder_temporal,
        condition_frames=FRAMES,
        token_size=latent_hw[0] * latent_hw[1],
    )
    cfg.encoder.width_list, cfg.encoder.depth_list = list(WIDTHS), list(ENC_DEPTHS)
    cfg.decoder.width_list, cfg.decoder.depth_list = list(WIDTHS), list(DEC_DEPTHS)
    with no_cuda():
        net = ref.DCAE(cfg)
    _randomise(net, seed)
    return net.eval()


def build_ours(decoder_temporal: bool = True) -> EponaDCAE:
    return EponaDCAE(
        widths=WIDTHS,
        encoder_depths=ENC_DEPTHS,
        decoder_depths=DEC_DEPTHS,
        decoder_temporal=decoder_temporal,
        temporal_frames=FRAMES,
    ).eval()


def assert_rel(ours: torch.Tensor, theirs: torch.Tensor, rtol: float = RTOL) -> None:
    assert ours.shape == theirs.shape, (ours.shape, theirs.shape)
    err = (ours.double() - theirs.double()).abs().max().item()
    scale = theirs.double().abs().max().item()
    assert err <= rtol * scale, f"max abs error {err:.3g} > {rtol} * max |reference| {scale:.3g}"


def _reference_tokenizer(ref, net, patch_size: int = 1):
    """Epona's VAETokenizer around ``net`` (its constructor would build the full-size DC-AE)."""
    tok_mod = reference("models.modules.tokenizer")
    tok = tok_mod.VAETokenizer.__new__(tok_mod.VAETokenizer)
    torch.nn.Module.__init__(tok)
    tok.args = types.SimpleNamespace(patch_size=patch_size, vae_embed_dim=32)
    tok.vae = net
    return tok_mod, tok


@pytest.fixture(scope="module")
def pair(ref):
    theirs = build_reference(ref)
    ours = build_ours()
    load_dcae_state_dict(theirs.state_dict(), ours)
    return theirs, ours


def _latents(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, 32, *LATENT_HW, generator=torch.Generator().manual_seed(seed))


def test_state_dict_keys_and_shapes_equal_the_reference(ref, pair):
    theirs, ours = pair
    a = {k: tuple(v.shape) for k, v in theirs.state_dict().items()}
    b = {k: tuple(v.shape) for k, v in ours.state_dict().items()}
    assert a == b
    plain = build_reference(ref, decoder_temporal=False)
    assert {k: tuple(v.shape) for k, v in plain.state_dict().items()} == {
        k: tuple(v.shape) for k, v in build_ours(decoder_temporal=False).state_dict().items()
    }


def test_full_size_layout_equals_eponas(ref):
    """The released checkpoints' layout: Epona's nuPlan DC-AE at full size (on the meta device, no
    memory), 428 keys, 323.6 M parameters, read back by dcae_architecture."""
    cfg = ref.dc_ae_f32c32("dc-ae-f32c32-mix-1.0", add_decoder_temporal=True, condition_frames=6, token_size=16 * 32)
    with no_cuda(), torch.device("meta"):
        theirs = ref.DCAE(cfg)
        ours = EponaDCAE()
    a = {k: tuple(v.shape) for k, v in theirs.state_dict().items()}
    assert a == {k: tuple(v.shape) for k, v in ours.state_dict().items()}
    assert sum(p.numel() for p in ours.parameters()) == 323_643_820
    arch = dcae_architecture(theirs.state_dict())
    assert arch == {
        "widths": (128, 256, 512, 512, 1024, 1024),
        "encoder_depths": (0, 4, 8, 2, 2, 2),
        "decoder_depths": (0, 5, 10, 2, 2, 2),
        "latent_channels": 32,
        "temporal": True,
    }


def test_encode_matches_reference(pair):
    theirs, ours = pair
    x = torch.rand(2, 3, *IMAGE, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        assert_rel(ours.encode(x), theirs.encode(x))


def test_encoder_temporal_blocks_match_reference(ref):
    """``add_encoder_temporal`` (off in Epona's released configurations): the same blocks after the
    encoder, every frame alone."""
    theirs = build_reference(ref, encoder_temporal=True, decoder_temporal=False, seed=21)
    ours = EponaDCAE(
        widths=WIDTHS,
        encoder_depths=ENC_DEPTHS,
        decoder_depths=DEC_DEPTHS,
        encoder_temporal=True,
        decoder_temporal=False,
        temporal_frames=FRAMES,
    ).eval()
    load_dcae_state_dict(theirs.state_dict(), ours)
    x = torch.rand(2, 3, *IMAGE, generator=torch.Generator().manual_seed(22)) * 2 - 1
    z = _latents(2, 23)
    with torch.no_grad(), no_cuda():
        enc, dec = theirs.encode(x), theirs.decode(z)
    with torch.no_grad():
        assert_rel(ours.encode(x), enc)
        assert_rel(ours.decode(z), dec)


def test_decode_single_frame_matches_reference(pair):
    theirs, ours = pair
    z = _latents(3, 2)
    with torch.no_grad(), no_cuda():
        expected = theirs.decode(z, is_video=False)
    with torch.no_grad():
        got = ours.decode(z)
    assert_rel(got, expected)
    # the temporal blocks are not an identity here: without them the output differs
    with torch.no_grad():
        plain = ours.decoder(z)
    assert (plain - expected).abs().max() > 1e-3 * expected.abs().max()


def test_decode_window_matches_reference_and_is_causal(pair):
    theirs, ours = pair
    b = 2
    z = _latents(b * FRAMES, 3)  # Epona's "(b f) c h w"
    with torch.no_grad(), no_cuda():
        expected = theirs.decode(z, is_video=True)
    with torch.no_grad():
        got = ours.decode_window(z.reshape(b, FRAMES, *z.shape[1:]))
        prefix = ours.decode_window(z.reshape(b, FRAMES, *z.shape[1:])[:, :3])
    expected = expected.reshape(b, FRAMES, *expected.shape[1:])
    assert_rel(got, expected)
    assert_rel(prefix, expected[:, :3])
    # window context matters: frame 3 of the window differs from frame 3 decoded alone
    with torch.no_grad():
        alone = ours.decode(z.reshape(b, FRAMES, *z.shape[1:])[:, 3])
    assert (alone - expected[:, 3]).abs().max() > 1e-3 * expected.abs().max()
    with pytest.raises(ValueError, match="at most temporal_frames = 6"):
        ours.decode_window(torch.zeros(1, FRAMES + 1, 32, *LATENT_HW))


def test_decode_window_on_a_larger_grid(ref):
    """128 x 512 frames: a 4 x 16 latent grid, 64 positions for the space RoPE (Epona's nuPlan grid is
    16 x 32)."""
    hw = (4, 16)
    theirs = build_reference(ref, seed=19, latent_hw=hw)
    ours = build_ours()
    load_dcae_state_dict(theirs.state_dict(), ours)
    z = torch.randn(FRAMES, 32, *hw, generator=torch.Generator().manual_seed(20))
    with torch.no_grad(), no_cuda():
        expected = theirs.decode(z, is_video=True)
    with torch.no_grad():
        assert_rel(ours.decode_window(z[None])[0], expected)


@pytest.mark.parametrize("patch_size", [1, 2])
def test_codec_matches_eponas_tokenizer(ref, pair, patch_size):
    theirs, ours = pair
    tok_mod, tok = _reference_tokenizer(ref, theirs, patch_size)
    codec = EponaDCAECodec(ours, IMAGE, patch_size=patch_size)
    grid = (LATENT_HW[0] // patch_size, LATENT_HW[1] // patch_size)
    assert codec.grid == grid and codec.channels == 32 * patch_size**2 and codec.window == FRAMES
    frames = torch.rand(2, 3, *IMAGE, generator=torch.Generator().manual_seed(4))
    with torch.no_grad(), no_cuda():
        # Epona's frames are in [-1, 1]; encode_to_z takes [b, t, 3, H, W]
        expected = tok.encode_to_z((frames * 2 - 1)[:, None])[:, 0]
    latents = codec.encode(frames)
    assert latents.shape == (2, codec.tokens, codec.channels) and latents.dtype == torch.float32
    assert_rel(latents, expected)

    with torch.no_grad(), no_cuda():
        img = tok.z_to_image(latents.reshape(2, *grid, codec.channels))
    out = codec.decode(latents)
    assert out.shape == (2, 3, *IMAGE) and out.min() >= 0 and out.max() <= 1
    assert_rel(out, img)

    window = torch.randn(1, FRAMES, codec.tokens, codec.channels, generator=torch.Generator().manual_seed(5))
    with torch.no_grad(), no_cuda():
        vid = tok.z_to_image(window.reshape(FRAMES, *grid, codec.channels), is_video=True)
    got = codec.decode_window(window)
    assert got.shape == (1, FRAMES, 3, *IMAGE)
    assert_rel(got[0], vid)


def test_codec_rejects_bad_shapes():
    ours = build_ours()
    codec = EponaDCAECodec(ours, IMAGE)
    with pytest.raises(ValueError, match=r"frames must have shape \[b, 3, 64, 128\]"):
        codec.encode(torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match=r"latents must have shape \[b, 8, 32\]"):
        codec.decode(torch.zeros(1, 8, 16))
    with pytest.raises(ValueError, match="a window holds 1 to 6 frames"):
        codec.decode_window(torch.zeros(1, 7, 8, 32))
    with pytest.raises(ValueError, match="not divisible"):
        EponaDCAECodec(ours, (64, 100))


def test_codec_runs_in_bfloat16(pair):
    _, ours = pair
    frames = torch.rand(1, 3, *IMAGE, generator=torch.Generator().manual_seed(6))
    ref32 = EponaDCAECodec(ours, IMAGE)
    bf = build_ours()
    bf.load_state_dict(ours.state_dict())
    codec = EponaDCAECodec(bf.to(torch.bfloat16), IMAGE)
    lat = codec.encode(frames)
    assert lat.dtype == torch.float32
    assert_rel(lat, ref32.encode(frames), rtol=5e-2)
    win = codec.decode_window(lat[:, None].expand(1, 3, *lat.shape[1:]))
    assert win.dtype == torch.float32 and torch.isfinite(win).all()
    assert_rel(codec.decode(lat), ref32.decode(lat), rtol=5e-2)


# -- checkpoints ----------------------------------------------------------------------------------


def test_loader_reads_eponas_checkpoint_file_and_infers_the_architecture(ref, pair, tmp_path):
    theirs, _ = pair
    path = tmp_path / "dcae_td.pkl"
    torch.save({"model": theirs.state_dict()}, path)  # as Epona's DCAE.load_model reads it
    arch = dcae_architecture(theirs.state_dict())
    assert arch == {
        "widths": WIDTHS,
        "encoder_depths": ENC_DEPTHS,
        "decoder_depths": DEC_DEPTHS,
        "latent_channels": 32,
        "temporal": True,
    }
    net = load_dcae_state_dict(path, temporal_frames=FRAMES)
    assert net.decoder_temporal and not net.encoder_temporal
    z = _latents(FRAMES, 7)
    with torch.no_grad(), no_cuda():
        expected = theirs.decode(z, is_video=True)
    with torch.no_grad():
        assert_rel(net.decode_window(z[None])[0], expected)


def test_loader_reads_mit_layout_without_temporal_blocks(ref, tmp_path):
    from safetensors.torch import save_file

    plain = build_reference(ref, decoder_temporal=False, seed=8)  # MIT Han Lab's DC-AE: no temporal blocks
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in plain.state_dict().items()}, str(path))
    net = load_dcae_state_dict(path)
    assert not net.decoder_temporal and not hasattr(net, "causal_time_block")
    codec = EponaDCAECodec(net, IMAGE)
    assert codec.window == 1
    z = _latents(4, 9)
    with torch.no_grad():
        expected = plain.decode(z)
        assert_rel(net.decode(z), expected)
    # window decoding without temporal blocks: every frame alone
    tokens = z.permute(0, 2, 3, 1).reshape(1, 4, codec.tokens, 32)
    assert_rel(codec.decode_window(tokens)[0], (expected / 2 + 0.5).clamp(0, 1))
    x = torch.rand(1, 3, *IMAGE, generator=torch.Generator().manual_seed(10)) * 2 - 1
    with torch.no_grad():
        assert_rel(net.encode(x), plain.encode(x))
    # efficientvit's own torch files hold {"state_dict": ...}
    pt = tmp_path / "dc_ae.pt"
    torch.save({"state_dict": plain.state_dict()}, pt)
    assert not load_dcae_state_dict(pt).decoder_temporal
    # a network built with temporal blocks cannot take it: the blocks would be missing
    with pytest.raises(ValueError, match=r"missing keys: causal_time_block\.0\.attention\.wk\.weight"):
        load_dcae_state_dict(path, build_ours(decoder_temporal=True))


def test_loader_errors_list_the_keys_and_load_nothing():
    source = build_ours()
    _randomise(source, 15)
    good = source.state_dict()
    target = build_ours()
    before = {k: v.clone() for k, v in target.state_dict().items()}

    sd = dict(good)
    del sd["decoder.project_in.main.conv.weight"]
    sd["decoder.extra.weight"] = torch.zeros(3)
    sd["encoder.project_in.conv.conv.weight"] = torch.zeros(5, 3, 3, 3)
    with pytest.raises(ValueError) as e:
        load_dcae_state_dict(sd, target)
    msg = str(e.value)
    assert "1 missing keys: decoder.project_in.main.conv.weight" in msg
    assert "1 unexpected keys: decoder.extra.weight" in msg
    assert (
        "1 keys of the wrong shape: encoder.project_in.conv.conv.weight (file [5, 3, 3, 3], model [4, 3, 3, 3])" in msg
    )
    for k, v in target.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} changed by a failed load"

    # temporal blocks where the network has none are unexpected
    with pytest.raises(ValueError, match=r"unexpected keys: causal_time_block\.0\."):
        load_dcae_state_dict(good, build_ours(decoder_temporal=False))
    # batch-norm counters may be absent
    no_counters = {k: v for k, v in good.items() if not k.endswith("num_batches_tracked")}
    load_dcae_state_dict(no_counters, build_ours())


def test_loader_rejects_what_is_not_a_dcae_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_dcae_state_dict(tmp_path / "absent.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot be read"):
        load_dcae_state_dict(bad)
    with pytest.raises(ValueError, match="diffusers' AutoencoderDC layout"):
        load_dcae_state_dict({"encoder.conv_in.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match="not a DC-AE state dict"):
        load_dcae_state_dict({"foo": torch.zeros(1)})


def test_codec_from_config(pair, caplog):
    theirs, _ = pair
    cfg = EponaConfig(image_size=IMAGE)  # nuPlan's: add_decoder_temporal, temporal_patch_size 6
    codec = EponaDCAECodec.from_config(cfg, theirs.state_dict())
    assert codec.grid == LATENT_HW and codec.channels == 32 and codec.window == FRAMES
    z = torch.randn(1, FRAMES, codec.tokens, 32, generator=torch.Generator().manual_seed(11))
    with torch.no_grad(), no_cuda():
        expected = theirs.decode(z[0].reshape(FRAMES, *LATENT_HW, 32).permute(0, 3, 1, 2), is_video=True)
    assert_rel(codec.decode_window(z)[0], (expected / 2 + 0.5).clamp(0, 1))
    # nuScenes' configuration decodes without temporal blocks: Epona's fine-tuned checkpoint has them
    with pytest.raises(ValueError, match="unexpected keys: causal_time_block"):
        EponaDCAECodec.from_config(
            EponaConfig(image_size=IMAGE, add_decoder_temporal=False, temporal_patch_size=1), theirs.state_dict()
        )
    with pytest.raises(ValueError, match="vae_embed_dim and downsample_size must be 32"):
        EponaDCAECodec.from_config(EponaConfig(vae_embed_dim=16))


@pytest.mark.slow
def test_body_matches_diffusers_autoencoder_dc():
    """A second oracle for the encoder and decoder (and for the RMS norm, which the reference only
    has as a CUDA kernel): diffusers' AutoencoderDC in the f32c32-mix-1.0 configuration, loaded by
    diffusers' own conversion of the original DC-AE layout."""
    diffusers = pytest.importorskip("diffusers", reason="the second DC-AE oracle needs diffusers")
    try:
        from diffusers.loaders.single_file_utils import convert_autoencoder_dc_checkpoint_to_diffusers
    except ImportError as e:
        pytest.skip(f"diffusers has no DC-AE checkpoint conversion here: {e}")
    ours = build_ours(decoder_temporal=False)
    _randomise(ours, 12)
    original = {k: v.clone() for k, v in ours.state_dict().items()}
    converted = convert_autoencoder_dc_checkpoint_to_diffusers(original)
    blocks = ("ResBlock",) * 3 + ("EfficientViTBlock",) * 3
    ae = diffusers.AutoencoderDC(
        latent_channels=32,
        encoder_block_types=blocks,
        decoder_block_types=blocks,
        encoder_block_out_channels=WIDTHS,
        decoder_block_out_channels=WIDTHS,
        encoder_layers_per_block=ENC_DEPTHS,
        decoder_layers_per_block=DEC_DEPTHS,
        encoder_qkv_multiscales=((),) * 6,
        decoder_qkv_multiscales=((),) * 6,
        decoder_norm_types=("batch_norm",) * 3 + ("rms_norm",) * 3,
        decoder_act_fns=("relu",) * 3 + ("silu",) * 3,
    ).eval()
    ae.load_state_dict(converted, strict=True)
    x = torch.rand(2, 3, *IMAGE, generator=torch.Generator().manual_seed(13)) * 2 - 1
    z = _latents(2, 14)
    with torch.no_grad():
        assert_rel(ours.encode(x), ae.encode(x).latent)
        assert_rel(ours.decode(z), ae.decode(z).sample)


def test_loader_rejects_the_sana_architecture():
    with pytest.raises(ValueError, match="dc-ae-f32c32-sana"):
        load_dcae_state_dict({"encoder.stages.3.op_list.0.context_module.main.aggreg.0.0.weight": torch.zeros(1)})


# -- on a GPU -------------------------------------------------------------------------------------

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.gpu
def test_rms_norm_equals_eponas_triton_kernel(dtype):
    """Where Triton is at hand, Epona's fused kernel itself against our RMS norm."""
    pytest.importorskip("triton", reason="Epona's RMS-norm kernel needs triton")
    norm = reference("models.modules.dcae_layers.norm")
    kernel = reference("models.modules.dcae_layers.triton_rms_norm").TritonRMSNorm2dFunc
    g = torch.Generator().manual_seed(16)
    x = torch.randn(2, 64, 8, 300, generator=g).cuda().to(dtype)  # 2400 pixels: several kernel blocks
    ours = RMSNorm2d(64)
    with torch.no_grad():
        ours.weight.copy_(1 + 0.2 * torch.randn(64, generator=g))
        ours.bias.copy_(0.2 * torch.randn(64, generator=g))
    ours = ours.cuda().to(dtype)
    assert norm.TritonRMSNorm2d(64).eps == ours.eps
    with torch.no_grad():
        expected = kernel.apply(x, ours.weight, ours.bias, ours.eps)
        got = ours(x)
    assert got.dtype == expected.dtype == dtype
    assert_rel(got.float(), expected.float(), rtol=RTOL if dtype == torch.float32 else 1e-2)


@needs_cuda
@pytest.mark.gpu
def test_codec_runs_in_bfloat16_on_cuda():
    ours = build_ours()
    _randomise(ours, 17)
    cpu = EponaDCAECodec(ours, IMAGE)
    gpu_net = build_ours()
    gpu_net.load_state_dict(ours.state_dict())
    gpu = EponaDCAECodec(gpu_net.cuda().to(torch.bfloat16), IMAGE)
    frames = torch.rand(2, 3, *IMAGE, generator=torch.Generator().manual_seed(18))
    lat = gpu.encode(frames.cuda())
    assert lat.device.type == "cuda" and lat.dtype == torch.float32
    assert_rel(lat.cpu(), cpu.encode(frames), rtol=5e-2)
    window = lat[:, None].expand(2, FRAMES, *lat.shape[1:]).contiguous()
    got = gpu.decode_window(window)
    assert got.shape == (2, FRAMES, 3, *IMAGE) and torch.isfinite(got).all()
    # bf16 through a random-weight decoder: about 3e-2 of the range on a CPU (seeded), so 1e-1 here
    assert_rel(got.cpu(), cpu.decode_window(window.cpu()), rtol=1e-1)
