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
same encoder and decoder outputs (``tests/test_epona_dcae.py`` checks it), but it has no temporal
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
from typing import Mapping, Optional, Sequence, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..base import FrameCodec
from ..keys import check_state_dict
from .config import EponaConfig

#: DC-AE f32c32-mix-1.0 at full size: six stages; stages 0-2 residual conv blocks, 3-5
#: EfficientViT blocks; stage 0 has no blocks (the input is downsampled straight to stage 1).
F32C32_WIDTHS = (128, 256, 512, 512, 1024, 1024)
F32C32_ENCODER_DEPTHS = (0, 4, 8, 2, 2, 2)
F32C32_DECODER_DEPTHS = (0, 5, 10, 2, 2, 2)
#: first stage built from EfficientViT blocks (the ones before it are residual conv blocks)
_FIRST_VIT_STAGE = 3
_VIT_HEAD_DIM = 32

#: Epona's temporal blocks: five (causal time block, space block) pairs of width 32, 8 heads,
#: RoPE with base 1000 over the 4-wide heads, RMS norm eps 1e-5, SwiGLU MLP of width 256.
TEMPORAL_BLOCKS = 5
TEMPORAL_DIM = 32
TEMPORAL_HEADS = 8
TEMPORAL_ROPE_BASE = 1000.0
TEMPORAL_NORM_EPS = 1e-5
TEMPORAL_MLP = 256

StateDict = Mapping[str, torch.Tensor]
log = logging.getLogger(__name__)


# -- DC-AE building blocks (names follow the DC-AE's modules, so the state dict keys match) -----------


class RMSNorm2d(nn.Module):
    """RMS norm over the channels of ``[n, C, H, W]``: ``x / sqrt(mean_C(x^2) + eps) * weight + bias``,
    computed in float32 and returned in the input's dtype (the math of the DC-AE's ``trms2d``)."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.square().mean(dim=1, keepdim=True) + self.eps)
        y = y * self.weight.float().view(1, -1, 1, 1) + self.bias.float().view(1, -1, 1, 1)
        return y.to(x.dtype)


def _norm(kind: Optional[str], channels: int) -> Optional[nn.Module]:
    if kind is None:
        return None
    if kind == "trms2d":
        return RMSNorm2d(channels)
    if kind == "bn2d":
        return nn.BatchNorm2d(channels)
    raise ValueError(f"norm {kind!r} is not one of the DC-AE's (trms2d, bn2d)")


def _act(kind: Optional[str]) -> Optional[nn.Module]:
    if kind is None:
        return None
    if kind == "silu":
        return nn.SiLU()
    if kind == "relu":
        return nn.ReLU()
    raise ValueError(f"activation {kind!r} is not one of the DC-AE's (silu, relu)")


class ConvLayer(nn.Module):
    """Convolution (same padding), then an optional norm, then an optional activation."""

    def __init__(self, cin: int, cout: int, kernel: int, *, bias: bool, norm: Optional[str] = None,
                 act: Optional[str] = None, groups: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2, groups=groups, bias=bias)
        self.norm = _norm(norm, cout)
        self.act = _act(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.norm is not None:
            x = self.norm(x)
        if self.act is not None:
            x = self.act(x)
        return x


class OpSequential(nn.Module):
    """Modules applied in order (``op_list``)."""

    def __init__(self, ops: Sequence[Optional[nn.Module]]):
        super().__init__()
        self.op_list = nn.ModuleList([op for op in ops if op is not None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for op in self.op_list:
            x = op(x)
        return x


class ResidualBlock(nn.Module):
    """``main(x) + shortcut(x)`` (``main(x)`` alone without a shortcut)."""

    def __init__(self, main: nn.Module, shortcut: Optional[nn.Module]):
        super().__init__()
        self.main = main
        self.shortcut = shortcut

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.shortcut is None:
            return self.main(x)
        return self.main(x) + self.shortcut(x)


class ConvPixelUnshuffle(nn.Module):
    """Downsample by ``factor``: a 3x3 convolution to ``cout / factor^2`` channels, then pixel unshuffle."""

    def __init__(self, cin: int, cout: int, factor: int = 2):
        super().__init__()
        if cout % (factor * factor):
            raise ValueError(f"downsample: {cout} output channels are not divisible by {factor * factor}")
        self.factor = factor
        self.conv = ConvLayer(cin, cout // (factor * factor), 3, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_unshuffle(self.conv(x), self.factor)


class ConvPixelShuffle(nn.Module):
    """Upsample by ``factor``: a 3x3 convolution to ``cout * factor^2`` channels, then pixel shuffle."""

    def __init__(self, cin: int, cout: int, factor: int = 2):
        super().__init__()
        self.factor = factor
        self.conv = ConvLayer(cin, cout * factor * factor, 3, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_shuffle(self.conv(x), self.factor)


class ChannelAveragingShortcut(nn.Module):
    """Parameter-free downsample: pixel unshuffle, then the mean of each group of channels."""

    def __init__(self, cin: int, cout: int, factor: int):
        super().__init__()
        if (cin * factor * factor) % cout:
            raise ValueError(f"averaging shortcut: {cin}*{factor}^2 channels are not divisible by {cout}")
        self.cout, self.factor = cout, factor
        self.group = cin * factor * factor // cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pixel_unshuffle(x, self.factor)
        n, _, h, w = x.shape
        return x.view(n, self.cout, self.group, h, w).mean(dim=2)


class ChannelDuplicatingShortcut(nn.Module):
    """Parameter-free upsample: every channel repeated (interleaved), then pixel shuffle."""

    def __init__(self, cin: int, cout: int, factor: int):
        super().__init__()
        if (cout * factor * factor) % cin:
            raise ValueError(f"duplicating shortcut: {cout}*{factor}^2 channels are not divisible by {cin}")
        self.factor = factor
        self.repeats = cout * factor * factor // cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_shuffle(x.repeat_interleave(self.repeats, dim=1), self.factor)


class ResBlock(nn.Module):
    """Two 3x3 convolutions: bias + activation, then no bias + norm."""

    def __init__(self, channels: int, norm: str, act: str):
        super().__init__()
        self.conv1 = ConvLayer(channels, channels, 3, bias=True, act=act)
        self.conv2 = ConvLayer(channels, channels, 3, bias=False, norm=norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x))


class LiteMLA(nn.Module):
    """The DC-AE's ReLU linear attention over the pixels of a feature map, one ``qkv`` 1x1
    convolution (channels per head ``[q | k | v]``, head width 32), no multi-scale branch.

    Above ``head_dim`` pixels it is the linear form ``(v k^T) q / (1 k^T q)``; at or below it the
    quadratic form with the same normalisation, as the DC-AE switches. Both in float32.
    """

    eps = 1e-15

    def __init__(self, channels: int, norm: str, head_dim: int = _VIT_HEAD_DIM):
        super().__init__()
        if channels % head_dim:
            raise ValueError(f"attention: {channels} channels are not divisible by the head width {head_dim}")
        self.head_dim = head_dim
        self.qkv = ConvLayer(channels, 3 * channels, 1, bias=False)
        self.proj = ConvLayer(channels, channels, 1, bias=False, norm=norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        qkv = self.qkv(x)
        n, _, h, w = qkv.shape
        d = self.head_dim
        qkv = qkv.float().reshape(n, -1, 3 * d, h * w)
        q, k, v = F.relu(qkv[:, :, :d]), F.relu(qkv[:, :, d : 2 * d]), qkv[:, :, 2 * d :]
        if h * w > d:
            v1 = F.pad(v, (0, 0, 0, 1), value=1.0)  # a row of ones gives the normaliser
            out = (v1 @ k.transpose(-1, -2)) @ q
            out = out[:, :, :-1] / (out[:, :, -1:] + self.eps)
        else:
            att = k.transpose(-1, -2) @ q
            att = att / (att.sum(dim=2, keepdim=True) + self.eps)
            out = v @ att
        out = out.reshape(n, -1, h, w).to(x.dtype)
        return self.proj(out)


class GLUMBConv(nn.Module):
    """1x1 expand (x4, doubled for the gate) + SiLU, 3x3 depthwise, ``x * silu(gate)``, 1x1 project + norm."""

    def __init__(self, channels: int, norm: str, act: str, expand: int = 4):
        super().__init__()
        mid = channels * expand
        self.glu_act = _act(act)
        self.inverted_conv = ConvLayer(channels, 2 * mid, 1, bias=True, act=act)
        self.depth_conv = ConvLayer(2 * mid, 2 * mid, 3, bias=True, groups=2 * mid)
        self.point_conv = ConvLayer(mid, channels, 1, bias=False, norm=norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, gate = self.depth_conv(self.inverted_conv(x)).chunk(2, dim=1)
        return self.point_conv(x * self.glu_act(gate))


class EfficientViTBlock(nn.Module):
    """Residual attention (``context_module``), then a residual GLU conv block (``local_module``)."""

    def __init__(self, channels: int, norm: str, act: str):
        super().__init__()
        self.context_module = ResidualBlock(LiteMLA(channels, norm), nn.Identity())
        self.local_module = ResidualBlock(GLUMBConv(channels, norm, act), nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.local_module(self.context_module(x))


def _stage_blocks(stage: int, width: int, depth: int, norm: str, act: str) -> list:
    if stage < _FIRST_VIT_STAGE:
        return [ResidualBlock(ResBlock(width, norm, act), nn.Identity()) for _ in range(depth)]
    return [EfficientViTBlock(width, norm, act) for _ in range(depth)]


def _check_stages(widths: Sequence[int], depths: Sequence[int], what: str) -> None:
    if len(widths) != 6 or len(depths) != 6:
        raise ValueError(
            f"{what}: the f32c32 DC-AE has 6 stages, got widths {list(widths)} and depths {list(depths)}"
        )
    if any(d < 0 for d in depths) or depths[1] <= 0:
        raise ValueError(f"{what}: depths must be >= 0 and stage 1 must have blocks, got {list(depths)}")


class DCAEEncoder(nn.Module):
    """Frames ``[n, 3, H, W]`` (in [-1, 1]) -> latents ``[n, latent, H/32, W/32]``."""

    def __init__(self, widths: Sequence[int], depths: Sequence[int], latent_channels: int):
        super().__init__()
        _check_stages(widths, depths, "encoder")
        if depths[0] > 0:
            self.project_in = ConvLayer(3, widths[0], 3, bias=True)
        else:
            self.project_in = ConvPixelUnshuffle(3, widths[1], 2)
        stages = []
        for i, (width, depth) in enumerate(zip(widths, depths)):
            ops = _stage_blocks(i, width, depth, "trms2d", "silu")
            if i < len(widths) - 1 and depth > 0:
                ops.append(ResidualBlock(ConvPixelUnshuffle(width, widths[i + 1], 2),
                                         ChannelAveragingShortcut(width, widths[i + 1], 2)))
            stages.append(OpSequential(ops))
        self.stages = nn.ModuleList(stages)
        self.project_out = ResidualBlock(
            OpSequential([ConvLayer(widths[-1], latent_channels, 3, bias=True)]),
            ChannelAveragingShortcut(widths[-1], latent_channels, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.project_in(x)
        for stage in self.stages:
            x = stage(x)
        return self.project_out(x)


class DCAEDecoder(nn.Module):
    """Latents ``[n, latent, h, w]`` -> frames ``[n, 3, 32 h, 32 w]`` (in about [-1, 1]); stages
    0-2 use batch norm and ReLU, 3-5 RMS norm and SiLU; stages run from the deepest (5) up."""

    _NORMS = ("bn2d", "bn2d", "bn2d", "trms2d", "trms2d", "trms2d")
    _ACTS = ("relu", "relu", "relu", "silu", "silu", "silu")

    def __init__(self, widths: Sequence[int], depths: Sequence[int], latent_channels: int):
        super().__init__()
        _check_stages(widths, depths, "decoder")
        self.project_in = ResidualBlock(
            ConvLayer(latent_channels, widths[-1], 3, bias=True),
            ChannelDuplicatingShortcut(latent_channels, widths[-1], 1),
        )
        stages = []
        for i, (width, depth) in enumerate(zip(widths, depths)):
            ops = []
            if i < len(widths) - 1 and depth > 0:
                ops.append(ResidualBlock(ConvPixelShuffle(widths[i + 1], width, 2),
                                         ChannelDuplicatingShortcut(widths[i + 1], width, 2)))
            ops += _stage_blocks(i, width, depth, self._NORMS[i], self._ACTS[i])
            stages.append(OpSequential(ops))
        self.stages = nn.ModuleList(stages)
        top = widths[0] if depths[0] > 0 else widths[1]
        up = ConvLayer(top, 3, 3, bias=True) if depths[0] > 0 else ConvPixelShuffle(top, 3, 2)
        self.project_out = OpSequential([RMSNorm2d(top), nn.ReLU(), up])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.project_in(x)
        for stage in reversed(self.stages):
            x = stage(x)
        return self.project_out(x)


# -- Epona's temporal blocks ----------------------------------------------------------------------


class TokenRMSNorm(nn.Module):
    """RMS norm over the last dim, in float32, returned in the input's dtype, then ``* weight``."""

    def __init__(self, dim: int, eps: float = TEMPORAL_NORM_EPS):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = (xf * torch.rsqrt(xf.square().mean(dim=-1, keepdim=True) + self.eps)).to(x.dtype)
        return y * self.weight


def _rope_angles(length: int, head_dim: int, device: torch.device) -> tuple:
    """``(cos, sin)`` ``[length, head_dim / 2]`` of RoPE with base 1000 at positions ``0..length-1``."""
    freqs = 1.0 / (TEMPORAL_ROPE_BASE ** (torch.arange(0, head_dim, 2, device=device).float() / head_dim))
    angles = torch.outer(torch.arange(length, device=device, dtype=torch.float32), freqs)
    return torch.cos(angles), torch.sin(angles)


def _apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate the channel pairs ``(2i, 2i+1)`` of ``x [n, L, heads, head_dim]`` by the angles of each
    position (in float32)."""
    xf = x.float().reshape(*x.shape[:-1], -1, 2)
    a, b = xf[..., 0], xf[..., 1]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    return torch.stack((a * c - b * s, a * s + b * c), dim=-1).flatten(-2).to(x.dtype)


class TokenAttention(nn.Module):
    """Multi-head attention without biases (``wq``, ``wk``, ``wv``, ``wo``), RoPE on q and k."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.wq = nn.Linear(dim, dim, bias=False)
        self.wk = nn.Linear(dim, dim, bias=False)
        self.wv = nn.Linear(dim, dim, bias=False)
        self.wo = nn.Linear(dim, dim, bias=False)

    def forward(self, x: torch.Tensor, causal: bool) -> torch.Tensor:
        n, length, dim = x.shape
        shape = (n, length, self.heads, self.head_dim)
        q, k, v = self.wq(x).view(shape), self.wk(x).view(shape), self.wv(x).view(shape)
        cos, sin = _rope_angles(length, self.head_dim, x.device)
        q, k = _apply_rope(q, cos, sin), _apply_rope(k, cos, sin)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                             is_causal=causal)
        return self.wo(out.transpose(1, 2).reshape(n, length, dim))


class SwiGLU(nn.Module):
    """``w2(silu(w1 x) * w3 x)``, no biases."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w1 = nn.Linear(dim, hidden, bias=False)
        self.w2 = nn.Linear(hidden, dim, bias=False)
        self.w3 = nn.Linear(dim, hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class TemporalTransformerBlock(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm(x))``, then ``+ mlp(norm(.))``."""

    def __init__(self, dim: int = TEMPORAL_DIM, heads: int = TEMPORAL_HEADS, hidden: int = TEMPORAL_MLP):
        super().__init__()
        self.attention = TokenAttention(dim, heads)
        self.feed_forward = SwiGLU(dim, hidden)
        self.attention_norm = TokenRMSNorm(dim)
        self.ffn_norm = TokenRMSNorm(dim)

    def forward(self, x: torch.Tensor, causal: bool = False) -> torch.Tensor:
        h = x + self.attention(self.attention_norm(x), causal)
        return h + self.feed_forward(self.ffn_norm(h))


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
                raise ValueError(f"Epona's temporal blocks are {TEMPORAL_DIM} wide: latent_channels must be "
                                 f"{TEMPORAL_DIM}, got {latent_channels}")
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
            raise ValueError(
                f"a window holds at most temporal_frames = {self.temporal_frames} frames, got {f}"
            )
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


def _read_checkpoint(source: Union[str, os.PathLike, StateDict]) -> dict:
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
            stage, _, op = k[len(prefix):].split(".")[:3]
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
        raise ValueError(
            "not a DC-AE state dict: no key encoder.project_out.main.op_list.0.conv.weight"
        ) from None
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
    source: Union[str, os.PathLike, StateDict],
    dcae: Optional[EponaDCAE] = None,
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
        dcae = EponaDCAE(**arch, encoder_temporal=has_temporal and encoder_temporal,
                         decoder_temporal=has_temporal and decoder_temporal,
                         temporal_frames=temporal_frames)
    expected = dcae.state_dict()
    # BatchNorm's batch counters do not affect evaluation: a file may lack them
    check_state_dict(sd, {k: v.shape for k, v in expected.items()}, "DC-AE checkpoint",
                     may_lack=(".num_batches_tracked",))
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
        self.channels = dcae.latent_channels * self.patch_size ** 2

    @classmethod
    def from_config(
        cls,
        config: EponaConfig,
        checkpoint: Union[str, os.PathLike, StateDict, None] = None,
        *,
        device: Union[str, torch.device] = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> "EponaDCAECodec":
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
            dcae = EponaDCAE(encoder_temporal=config.add_encoder_temporal,
                             decoder_temporal=config.add_decoder_temporal,
                             temporal_frames=config.temporal_patch_size)
        else:
            dcae = load_dcae_state_dict(checkpoint, temporal_frames=config.temporal_patch_size,
                                        encoder_temporal=config.add_encoder_temporal,
                                        decoder_temporal=config.add_decoder_temporal)
            if config.add_decoder_temporal and not dcae.decoder_temporal:
                log.warning("the DC-AE checkpoint has no temporal blocks (MIT Han Lab's plain DC-AE): "
                            "frames are decoded one at a time")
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
