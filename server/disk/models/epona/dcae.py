"""Epona's frame codec: the DC-AE f32c32 autoencoder with Epona's temporal blocks, written by us.

The network is MIT Han Lab's DC-AE ``dc-ae-f32c32-mix-1.0`` (the configuration Epona's
``VAETokenizer`` always builds) plus Epona's two stacks of five small transformer blocks
(``causal_time_block``, ``space_block``, width 32 = the latent channels, 8 heads) that run on the
latent grid between the encoder and the decoder. Parameter names and shapes equal Epona's
``DCAE``, so :func:`load_dcae_state_dict` loads Epona's fine-tuned temporal-aware checkpoint and
MIT Han Lab's original ``dc-ae-f32c32-mix-1.0`` / ``in-1.0`` ones (the same architecture) without
renaming. MIT Han Lab's ``dc-ae-f32c32-sana-*`` autoencoders are another architecture
(multi-scale attention, interpolating upsamplers), which Epona's code does not build either: the
loader rejects them, saying so.

- :class:`EponaDCAE`: the network; ``encode`` ``[n, 3, H, W]`` in [-1, 1] -> ``[n, 32, H/32, W/32]``,
  ``decode`` the inverse, ``decode_window`` a window of frames with temporal context.
- :func:`load_dcae_state_dict`: reads a checkpoint (Epona's ``{"model": ...}`` torch file, MIT
  Han Lab's ``model.safetensors`` or ``{"state_dict": ...}``, or a mapping) and loads it strictly.
- :class:`EponaDCAECodec`: the :class:`~disk.models.base.FrameCodec` around it, with Epona's
  normalisation (frames ``x * 2 - 1`` in, ``y / 2 + 0.5`` out, no latent scaling factor) and its
  patchify of the latent grid into tokens.

Why not diffusers' ``AutoencoderDC``: it expresses the DC-AE body, and with diffusers' own key
conversion (renames, the ``qkv`` convolution split into ``to_q`` / ``to_k`` / ``to_v``) it gives the
same encoder and decoder outputs (``tests/epona/test_epona_dcae.py`` checks it), but it has no temporal
blocks, and loading through it would put diffusers' names, not the checkpoint's, in every load
error and in our own checkpoints, and make diffusers a runtime dependency of the server. The body
here keeps Epona's names end to end; diffusers serves as a second, independent oracle in the tests.

Numerics, as Epona computes them: the DC-AE's RMS norm (``trms2d``, a fused Triton kernel in
Epona that only runs on CUDA) normalises over channels in float32 with ``eps = 1e-5`` and casts
back to the input dtype, on every device here. The convolutional attention (``LiteMLA``) is
evaluated in float32 whatever the weights' dtype (Epona's float32 path exactly; under bf16 this is
more accurate than Epona's bf16 matmuls). Epona itself runs its DC-AE in float32 (its test scripts
decode outside the bf16 autocast); bf16 here is a serving choice.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence

import torch
import torch.nn as nn

from ..base import FrameCodec
from ..keys import check_state_dict
from .config import EponaConfig
from .dcae_blocks import (
    F32C32_DECODER_DEPTHS,
    F32C32_ENCODER_DEPTHS,
    F32C32_WIDTHS,
    TEMPORAL_BLOCKS,
    TEMPORAL_DIM,
    DCAEDecoder,
    DCAEEncoder,
    TemporalTransformerBlock,
)

StateDict = Mapping[str, torch.Tensor]
log = logging.getLogger(__name__)


# -- the whole network ----------------------------------------------------------------------------


class EponaDCAE(nn.Module):
    """Epona's temporal-aware DC-AE f32c32 (``state_dict`` keys and shapes equal Epona's ``DCAE``).

    ``temporal_frames`` is Epona's ``temporal_patch_size`` (its DC-AE's ``condition_frames``): the
    length of the window the temporal blocks were trained on. Without ``encoder_temporal`` and
    ``decoder_temporal`` the network has no temporal blocks (MIT Han Lab's plain DC-AE).
    Defaults: the full-size f32c32-mix-1.0 body.
    """

    def __init__(
        self,
        *,
        widths: Sequence[int] = F32C32_WIDTHS,
        encoder_depths: Sequence[int] = F32C32_ENCODER_DEPTHS,
        decoder_depths: Sequence[int] = F32C32_DECODER_DEPTHS,
        latent_channels: int = 32,
        encoder_temporal: bool = False,
        decoder_temporal: bool = True,
        temporal_frames: int = 6,
    ):
        super().__init__()
        self.latent_channels = int(latent_channels)
        self.encoder_temporal, self.decoder_temporal = bool(encoder_temporal), bool(decoder_temporal)
        self.temporal_frames = int(temporal_frames)
        self.encoder = DCAEEncoder(widths, encoder_depths, latent_channels)
        self.decoder = DCAEDecoder(widths, decoder_depths, latent_channels)
        if self.has_temporal:
            if latent_channels != TEMPORAL_DIM:
                raise ValueError(
                    f"Epona's temporal blocks are {TEMPORAL_DIM} wide: latent_channels must be "
                    f"{TEMPORAL_DIM}, got {latent_channels}"
                )
            if self.temporal_frames < 1:
                raise ValueError(f"temporal_frames must be >= 1, got {temporal_frames}")
            blocks = TEMPORAL_BLOCKS
            self.causal_time_block = nn.Sequential(*[TemporalTransformerBlock() for _ in range(blocks)])
            self.space_block = nn.Sequential(*[TemporalTransformerBlock() for _ in range(blocks)])
            # Epona starts them at zero: an exact identity until trained
            for p in list(self.causal_time_block.parameters()) + list(self.space_block.parameters()):
                nn.init.zeros_(p)

    @property
    def has_temporal(self) -> bool:
        return self.encoder_temporal or self.decoder_temporal

    @property
    def downsample(self) -> int:
        return 32

    def temporal(self, z: torch.Tensor) -> torch.Tensor:
        """Epona's temporal blocks on latents ``[b, f, C, h, w]`` (``f`` consecutive frames): each of
        the five pairs attends causally across the ``f`` frames at every latent pixel, then across the
        ``h * w`` pixels of every frame. Frame ``j`` depends on frames ``0..j`` only."""
        b, f, c, h, w = z.shape
        if f > self.temporal_frames:
            raise ValueError(f"a window holds at most temporal_frames = {self.temporal_frames} frames, got {f}")
        length = h * w
        x = z.reshape(b * f, c, length).transpose(1, 2)  # [(b f), L, C]
        for time_block, space_block in zip(self.causal_time_block, self.space_block):
            x = x.reshape(b, f, length, c).transpose(1, 2).reshape(b * length, f, c)
            x = time_block(x, causal=True)
            x = x.reshape(b, length, f, c).transpose(1, 2).reshape(b * f, length, c)
            x = space_block(x)
        return x.transpose(1, 2).reshape(b, f, c, h, w)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """``[n, 3, H, W]`` in [-1, 1] -> ``[n, C, H/32, W/32]``, every frame alone (as Epona encodes)."""
        z = self.encoder(x)
        if self.encoder_temporal:
            z = self.temporal(z.unsqueeze(1)).squeeze(1)
        return z

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """``[n, C, h, w]`` -> ``[n, 3, 32 h, 32 w]``, every frame alone (Epona's ``is_video=False``:
        the temporal blocks still run, on a window of one frame)."""
        if self.decoder_temporal:
            z = self.temporal(z.unsqueeze(1)).squeeze(1)
        return self.decoder(z)

    def decode_window(self, z: torch.Tensor) -> torch.Tensor:
        """``[b, f, C, h, w]`` -> ``[b, f, 3, 32 h, 32 w]`` with temporal context. ``f =
        temporal_frames`` is Epona's ``is_video=True``; a shorter window gives the first ``f``
        frames of a full one (the time attention is causal). Without decoder temporal blocks every
        frame is decoded alone, for any ``f``."""
        b, f = z.shape[:2]
        if self.decoder_temporal:
            z = self.temporal(z)
        out = self.decoder(z.reshape(b * f, *z.shape[2:]))
        return out.reshape(b, f, *out.shape[1:])


# -- checkpoints ----------------------------------------------------------------------------------

_TEMPORAL_PREFIXES = ("causal_time_block.", "space_block.")


def _read_checkpoint(source: str | os.PathLike | StateDict) -> dict:
    if isinstance(source, Mapping):
        sd = dict(source)
        where = "the state dict"
    else:
        path = os.fspath(source)
        where = repr(path)
        if not os.path.isfile(path):
            raise ValueError(f"DC-AE checkpoint {path!r} does not exist")
        try:
            if path.endswith(".safetensors"):
                from safetensors.torch import load_file

                sd = load_file(path, device="cpu")
            else:
                sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 (any reader error: the file is not a checkpoint)
            raise ValueError(f"DC-AE checkpoint {path!r} cannot be read: {e}") from e
    if not isinstance(sd, Mapping):
        raise ValueError(f"DC-AE checkpoint {where} is not a state dict (got {type(sd).__name__})")
    # Epona's DCAE.load_model reads torch files as {"model": ...}; MIT Han Lab's .pt as {"state_dict": ...}
    for wrapper in ("model", "state_dict"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = dict(sd[wrapper])
            break
    bad = sorted(k for k, v in sd.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if bad:
        raise ValueError(f"DC-AE checkpoint {where}: entries that are not tensors: {bad[:10]}")
    if any(".aggreg." in k for k in sd):
        raise ValueError(
            f"DC-AE checkpoint {where} has multi-scale attention ('aggreg' keys): it is a "
            "dc-ae-f32c32-sana-* autoencoder, a different architecture from the f32c32-mix-1.0 / "
            "in-1.0 that Epona builds (its own code cannot load it either); use Epona's fine-tuned "
            "DC-AE or mit-han-lab/dc-ae-f32c32-mix-1.0"
        )
    if any(k.startswith("encoder.conv_in.") or k.startswith("decoder.conv_out.") for k in sd):
        raise ValueError(
            f"DC-AE checkpoint {where} is in diffusers' AutoencoderDC layout (the '-diffusers' model "
            "repositories); use the original DC-AE checkpoint (model.safetensors of "
            "mit-han-lab/dc-ae-f32c32-mix-1.0) or Epona's fine-tuned one"
        )
    return sd


def _stage_ops(sd: StateDict, part: str) -> dict:
    """``{stage: number of ops}`` of ``encoder`` / ``decoder`` in a state dict."""
    ops: dict = {}
    prefix = f"{part}.stages."
    for k in sd:
        if k.startswith(prefix):
            stage, _, op = k[len(prefix) :].split(".")[:3]
            if stage.isdigit() and op.isdigit():
                ops[int(stage)] = max(ops.get(int(stage), 0), int(op) + 1)
    return ops


def dcae_architecture(state_dict: StateDict) -> dict:
    """The :class:`EponaDCAE` arguments (``widths``, ``encoder_depths``, ``decoder_depths``,
    ``latent_channels``) a DC-AE state dict was saved from, read from its keys and shapes (so a
    checkpoint at a reduced width loads too); plus ``temporal``: whether it holds temporal blocks.
    Raises :class:`ValueError` where it is not a six-stage (f32) DC-AE."""
    sd = state_dict
    try:
        latent = int(sd["encoder.project_out.main.op_list.0.conv.weight"].shape[0])
    except KeyError:
        raise ValueError("not a DC-AE state dict: no key encoder.project_out.main.op_list.0.conv.weight") from None
    enc, dec = _stage_ops(sd, "encoder"), _stage_ops(sd, "decoder")
    stages = max(list(enc) + list(dec) + [0]) + 1
    if stages != 6:
        raise ValueError(f"not a DC-AE f32c32: its encoder / decoder have {stages} stages, the f32c32 has 6")
    last = stages - 1
    enc_depths = [max(enc.get(i, 0) - (1 if i < last and enc.get(i, 0) else 0), 0) for i in range(stages)]
    dec_depths = [max(dec.get(i, 0) - (1 if i < last and dec.get(i, 0) else 0), 0) for i in range(stages)]
    widths = []
    for i in range(stages):
        width = None
        if enc_depths[i] > 0:
            for suffix in ("main.conv1.conv.weight", "context_module.main.proj.conv.weight"):
                key = f"encoder.stages.{i}.op_list.0.{suffix}"
                if key in sd:
                    width = int(sd[key].shape[0])
        widths.append(width)
    if widths[0] is None:  # stage 0 without blocks: the width only shapes the decoder's stage 0
        key = "decoder.stages.0.op_list.0.main.conv.conv.weight"
        widths[0] = int(sd[key].shape[0]) // 4 if key in sd else (widths[1] or 2) // 2
    if any(w is None for w in widths):
        raise ValueError(f"not a DC-AE f32c32: cannot read the stage widths from the encoder ({widths})")
    return {
        "widths": tuple(widths),
        "encoder_depths": tuple(enc_depths),
        "decoder_depths": tuple(dec_depths),
        "latent_channels": latent,
        "temporal": any(k.startswith(_TEMPORAL_PREFIXES) for k in sd),
    }


def load_dcae_state_dict(
    source: str | os.PathLike | StateDict,
    dcae: EponaDCAE | None = None,
    *,
    temporal_frames: int = 6,
    encoder_temporal: bool = False,
    decoder_temporal: bool = True,
) -> EponaDCAE:
    """Load a DC-AE checkpoint strictly and return the network (in eval mode).

    ``source``: a path (``.safetensors``: MIT Han Lab's ``model.safetensors``; otherwise a torch file,
    Epona's fine-tuned ``{"model": state_dict}`` or ``{"state_dict": ...}``) or a state dict. The keys
    are Epona's ``DCAE`` keys (MIT Han Lab's original checkpoints use the same names, without the
    temporal blocks).

    ``dcae``: the network to load into. Without it one is built with the widths and depths the
    checkpoint was saved with (:func:`dcae_architecture`; the full size for the released ones),
    with temporal blocks (``temporal_frames`` long; used by the encoder and / or the decoder as
    ``encoder_temporal`` and ``decoder_temporal`` say) exactly when the checkpoint holds them and
    one of the two is set. A checkpoint without temporal blocks (MIT Han Lab's) gives a plain
    DC-AE whose window decoding is per frame, which equals Epona's temporal-aware DC-AE with its
    temporal blocks at their zero initialisation (an exact identity).

    Raises :class:`ValueError` listing the missing, unexpected and mis-shaped keys (``BatchNorm``'s
    ``num_batches_tracked`` counters may be absent: they do not affect evaluation); nothing is
    loaded then.
    """
    sd = _read_checkpoint(source)
    if dcae is None:
        arch = dcae_architecture(sd)
        has_temporal = arch.pop("temporal")
        dcae = EponaDCAE(
            **arch,
            encoder_temporal=has_temporal and encoder_temporal,
            decoder_temporal=has_temporal and decoder_temporal,
            temporal_frames=temporal_frames,
        )
    expected = dcae.state_dict()
    # BatchNorm's batch counters do not affect evaluation: a file may lack them
    check_state_dict(
        sd, {k: v.shape for k, v in expected.items()}, "DC-AE checkpoint", may_lack=(".num_batches_tracked",)
    )
    full = {k: sd.get(k, v) for k, v in expected.items()}
    dcae.load_state_dict(full, strict=True)
    return dcae.eval()


# -- the frame codec ------------------------------------------------------------------------------


class EponaDCAECodec(FrameCodec):
    """Epona's DC-AE as our :class:`~disk.models.base.FrameCodec`.

    ``encode``: frames ``[b, 3, H, W]`` in [0, 1] -> ``x * 2 - 1`` -> DC-AE encoder -> latents
    ``[b, tokens, channels]``; ``decode``: the inverse, ``y / 2 + 0.5`` clamped to [0, 1]. There is
    no latent scaling factor: Epona's world model works on the raw encoder output. With
    ``patch_size`` p each token is a ``p x p`` patch of the latent grid (channels ordered
    ``(channel, row, column)``, Epona's ``patchify``); tokens are row-major over ``grid``.

    ``decode`` decodes every frame alone (Epona's ``z_to_image(is_video=False)``: the temporal
    blocks run on a window of one frame). :meth:`decode_window` decodes ``[b, f, tokens,
    channels]`` with temporal context (``is_video=True``). Epona's nuPlan / nuScenes test scripts
    decode the context frames one at a time and the predicted frames in consecutive windows of
    ``temporal_patch_size`` from the first prediction (a last, incomplete window frame by frame;
    its demo scripts decode every frame alone). The time attention is causal, so a stream can show
    each predicted frame at once with Epona's window result: ``decode_window`` of the frames since
    the current window began, keeping the last one.

    Inputs may be any float dtype; the network runs in its own dtype and on its own device;
    outputs are float32 on that device.
    """

    def __init__(self, dcae: EponaDCAE, image_size: tuple, patch_size: int = 1):
        h, w = int(image_size[0]), int(image_size[1])
        f = dcae.downsample * int(patch_size)
        if patch_size < 1 or h % f or w % f:
            raise ValueError(f"image_size {h}x{w} is not divisible by downsample * patch_size = {f}")
        self.dcae = dcae.eval()
        self.image_size = (h, w)
        self.patch_size = int(patch_size)
        self.latent_hw = (h // dcae.downsample, w // dcae.downsample)
        self.grid = (h // f, w // f)
        self.channels = dcae.latent_channels * self.patch_size**2

    @classmethod
    def from_config(
        cls,
        config: EponaConfig,
        checkpoint: str | os.PathLike | StateDict | None = None,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> EponaDCAECodec:
        """The full-size codec of an Epona configuration (``image_size``, ``patch_size``,
        ``add_encoder_temporal``, ``add_decoder_temporal``, ``temporal_patch_size``; ``vae_embed_dim``
        and ``downsample_size`` must be 32, the f32c32). With ``checkpoint`` its weights are loaded by
        :func:`load_dcae_state_dict` (a checkpoint without temporal blocks gives a codec without
        them); without it the weights are random (the temporal blocks at Epona's zero start)."""
        if config.vae_embed_dim != 32 or config.downsample_size != 32:
            raise ValueError(
                "the Epona DC-AE is the f32c32: vae_embed_dim and downsample_size must be 32, got "
                f"{config.vae_embed_dim} and {config.downsample_size}"
            )
        if checkpoint is None:
            dcae = EponaDCAE(
                encoder_temporal=config.add_encoder_temporal,
                decoder_temporal=config.add_decoder_temporal,
                temporal_frames=config.temporal_patch_size,
            )
        else:
            dcae = load_dcae_state_dict(
                checkpoint,
                temporal_frames=config.temporal_patch_size,
                encoder_temporal=config.add_encoder_temporal,
                decoder_temporal=config.add_decoder_temporal,
            )
            if config.add_decoder_temporal and not dcae.decoder_temporal:
                log.warning(
                    "the DC-AE checkpoint has no temporal blocks (MIT Han Lab's plain DC-AE): "
                    "frames are decoded one at a time"
                )
        return cls(dcae.to(device=device, dtype=dtype), config.image_size, config.patch_size)

    @property
    def window(self) -> int:
        """Frames :meth:`decode_window` decodes together (1 without decoder temporal blocks)."""
        return self.dcae.temporal_frames if self.dcae.decoder_temporal else 1

    def _param(self) -> torch.Tensor:
        return next(self.dcae.parameters())

    def _to_tokens(self, z: torch.Tensor) -> torch.Tensor:
        n, c = z.shape[:2]
        p = self.patch_size
        (r, k) = self.grid
        z = z.reshape(n, c, r, p, k, p).permute(0, 2, 4, 1, 3, 5)
        return z.reshape(n, r * k, self.channels)

    def _from_tokens(self, latents: torch.Tensor) -> torch.Tensor:
        n = latents.shape[0]
        p = self.patch_size
        (r, k) = self.grid
        c = self.channels // (p * p)
        z = latents.reshape(n, r, k, c, p, p).permute(0, 3, 1, 4, 2, 5)
        return z.reshape(n, c, r * p, k * p)

    def _check_latents(self, latents: torch.Tensor, window: bool) -> None:
        lead = "[b, f, " if window else "[b, "
        if latents.dim() != (4 if window else 3) or tuple(latents.shape[-2:]) != (self.tokens, self.channels):
            raise ValueError(
                f"latents must have shape {lead}{self.tokens}, {self.channels}], got {tuple(latents.shape)}"
            )
        if window:
            f = latents.shape[1]
            if f < 1 or (self.dcae.decoder_temporal and f > self.window):
                raise ValueError(f"a window holds 1 to {self.window} frames (temporal_patch_size), got {f}")

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        h, w = self.image_size
        if frames.dim() != 4 or tuple(frames.shape[1:]) != (3, h, w):
            raise ValueError(f"frames must have shape [b, 3, {h}, {w}], got {tuple(frames.shape)}")
        p = self._param()
        x = frames.to(device=p.device, dtype=torch.float32) * 2.0 - 1.0
        z = self.dcae.encode(x.to(p.dtype))
        return self._to_tokens(z.float())

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        self._check_latents(latents, window=False)
        p = self._param()
        z = self._from_tokens(latents.to(device=p.device, dtype=p.dtype))
        return (self.dcae.decode(z).float() / 2.0 + 0.5).clamp(0.0, 1.0)

    @torch.no_grad()
    def decode_window(self, latents: torch.Tensor) -> torch.Tensor:
        """``[b, f, tokens, channels]`` (``1 <= f <= window``, consecutive frames, oldest first) ->
        frames ``[b, f, 3, H, W]`` in [0, 1], decoded together through the temporal blocks."""
        self._check_latents(latents, window=True)
        b, f = latents.shape[:2]
        p = self._param()
        flat = latents.reshape(b * f, self.tokens, self.channels)
        z = self._from_tokens(flat.to(device=p.device, dtype=p.dtype))
        z = z.reshape(b, f, *z.shape[1:])
        return (self.dcae.decode_window(z).float() / 2.0 + 0.5).clamp(0.0, 1.0)
