"""The building blocks of Epona's frame codec (see :mod:`.dcae`): the DC-AE f32c32 body (residual conv
and EfficientViT blocks, the encoder and the decoder; module names follow the DC-AE's, so the state dict
keys match) and Epona's temporal transformer blocks on the latent grid."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

#: DC-AE f32c32-mix-1.0 at full size: six stages; stages 0-2 residual conv blocks, 3-5
#: EfficientViT blocks; stage 0 has no blocks (the input is downsampled straight to stage 1).
F32C32_WIDTHS = (128, 256, 512, 512, 1024, 1024)
F32C32_ENCODER_DEPTHS = (0, 4, 8, 2, 2, 2)
F32C32_DECODER_DEPTHS = (0, 5, 10, 2, 2, 2)
#: first stage built from EfficientViT blocks (the ones before it are residual conv blocks)
FIRST_VIT_STAGE = 3
VIT_HEAD_DIM = 32

#: Epona's temporal blocks: five (causal time block, space block) pairs of width 32, 8 heads,
#: RoPE with base 1000 over the 4-wide heads, RMS norm eps 1e-5, SwiGLU MLP of width 256.
TEMPORAL_BLOCKS = 5
TEMPORAL_DIM = 32
TEMPORAL_HEADS = 8
TEMPORAL_ROPE_BASE = 1000.0
TEMPORAL_NORM_EPS = 1e-5
TEMPORAL_MLP = 256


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


def _norm(kind: str | None, channels: int) -> nn.Module | None:
    if kind is None:
        return None
    if kind == "trms2d":
        return RMSNorm2d(channels)
    if kind == "bn2d":
        return nn.BatchNorm2d(channels)
    raise ValueError(f"norm {kind!r} is not one of the DC-AE's (trms2d, bn2d)")


def _act(kind: str | None) -> nn.Module | None:
    if kind is None:
        return None
    if kind == "silu":
        return nn.SiLU()
    if kind == "relu":
        return nn.ReLU()
    raise ValueError(f"activation {kind!r} is not one of the DC-AE's (silu, relu)")


class ConvLayer(nn.Module):
    """Convolution (same padding), then an optional norm, then an optional activation."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: int,
        *,
        bias: bool,
        norm: str | None = None,
        act: str | None = None,
        groups: int = 1,
    ):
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

    def __init__(self, ops: Sequence[nn.Module | None]):
        super().__init__()
        self.op_list = nn.ModuleList([op for op in ops if op is not None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for op in self.op_list:
            x = op(x)
        return x


class ResidualBlock(nn.Module):
    """``main(x) + shortcut(x)`` (``main(x)`` alone without a shortcut)."""

    def __init__(self, main: nn.Module, shortcut: nn.Module | None):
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

    def __init__(self, channels: int, norm: str, head_dim: int = VIT_HEAD_DIM):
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
        glu_act = _act(act)
        assert glu_act is not None, "GLUMBConv needs a gate activation"
        self.glu_act = glu_act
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
    if stage < FIRST_VIT_STAGE:
        return [ResidualBlock(ResBlock(width, norm, act), nn.Identity()) for _ in range(depth)]
    return [EfficientViTBlock(width, norm, act) for _ in range(depth)]


def _check_stages(widths: Sequence[int], depths: Sequence[int], what: str) -> None:
    if len(widths) != 6 or len(depths) != 6:
        raise ValueError(f"{what}: the f32c32 DC-AE has 6 stages, got widths {list(widths)} and depths {list(depths)}")
    if any(d < 0 for d in depths) or depths[1] <= 0:
        raise ValueError(f"{what}: depths must be >= 0 and stage 1 must have blocks, got {list(depths)}")


class DCAEEncoder(nn.Module):
    """Frames ``[n, 3, H, W]`` (in [-1, 1]) -> latents ``[n, latent, H/32, W/32]``."""

    def __init__(self, widths: Sequence[int], depths: Sequence[int], latent_channels: int):
        super().__init__()
        _check_stages(widths, depths, "encoder")
        self.project_in: nn.Module
        if depths[0] > 0:
            self.project_in = ConvLayer(3, widths[0], 3, bias=True)
        else:
            self.project_in = ConvPixelUnshuffle(3, widths[1], 2)
        stages = []
        for i, (width, depth) in enumerate(zip(widths, depths)):
            ops = _stage_blocks(i, width, depth, "trms2d", "silu")
            if i < len(widths) - 1 and depth > 0:
                ops.append(
                    ResidualBlock(
                        ConvPixelUnshuffle(width, widths[i + 1], 2), ChannelAveragingShortcut(width, widths[i + 1], 2)
                    )
                )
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
                ops.append(
                    ResidualBlock(
                        ConvPixelShuffle(widths[i + 1], width, 2), ChannelDuplicatingShortcut(widths[i + 1], width, 2)
                    )
                )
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
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), is_causal=causal)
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
