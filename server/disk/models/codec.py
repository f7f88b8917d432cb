"""Frame codecs: frames ``[b, 3, H, W]`` in [0, 1] <-> vision latents ``[b, tokens, channels]``.

- :class:`PatchCodec`: a lossless pixel patchify codec: each ``p x p`` patch of
  the frame is one token of ``3 * p * p`` channels, mapped to [-1, 1] by ``x * 2 - 1``.
- :class:`ConvCodec`: a learnt convolutional autoencoder in the DC-AE slot (the tiny model's codec:
  downsampling 8, 16 channels, so a 64 x 128 frame is an 8 x 16 grid of 16-channel tokens), trained
  on world frames by :mod:`disk.training.codec`; its weights travel in the model checkpoint
  (keys ``codec.*``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .base import FrameCodec


def _check_frames(frames: torch.Tensor, image_size: tuple[int, int]) -> None:
    if frames.dim() != 4 or frames.shape[1] != 3 or tuple(frames.shape[2:]) != tuple(image_size):
        raise ValueError(f"frames must have shape [b, 3, {image_size[0]}, {image_size[1]}], got {tuple(frames.shape)}")


class PatchCodec(FrameCodec):
    """Pixel patchify codec: ``[b, 3, H, W]`` -> ``[b, (H/p) * (W/p), 3 * p * p]``.

    Tokens are in row-major order over the ``(H/p, W/p)`` grid; the channels of a token are ordered
    ``(colour, row in patch, column in patch)``. ``decode`` is the exact inverse of ``encode``
    (clamped to [0, 1]).
    """

    def __init__(self, image_size: tuple[int, int], patch: int):
        h, w = int(image_size[0]), int(image_size[1])
        if patch <= 0 or h % patch or w % patch:
            raise ValueError(f"image size {h}x{w} is not divisible by patch size {patch}")
        self.image_size = (h, w)
        self.patch = int(patch)
        self.grid = (h // patch, w // patch)
        self.channels = 3 * patch * patch

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        _check_frames(frames, self.image_size)
        b = frames.shape[0]
        (r, c), p = self.grid, self.patch
        x = frames.float().reshape(b, 3, r, p, c, p).permute(0, 2, 4, 1, 3, 5)
        return x.reshape(b, r * c, self.channels) * 2.0 - 1.0

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.dim() != 3 or tuple(latents.shape[1:]) != (self.tokens, self.channels):
            raise ValueError(f"latents must have shape [b, {self.tokens}, {self.channels}], got {tuple(latents.shape)}")
        b = latents.shape[0]
        (r, c), p = self.grid, self.patch
        x = ((latents.float() + 1.0) * 0.5).reshape(b, r, c, 3, p, p).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, 3, r * p, c * p).clamp(0.0, 1.0)


# -- the learnt convolutional codec -----------------------------------------------------------------
class _ResBlock(nn.Module):
    """``x + conv3x3(SiLU(GroupNorm(conv3x3(SiLU(GroupNorm(x))))))``."""

    def __init__(self, ch: int):
        super().__init__()
        groups = 8 if ch % 8 == 0 else 1
        self.n1 = nn.GroupNorm(groups, ch)
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.n2 = nn.GroupNorm(groups, ch)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.c2(F.silu(self.n2(self.c1(F.silu(self.n1(x))))))


class ConvAutoencoder(nn.Module):
    """A small convolutional autoencoder with downsampling ``2 ** len(widths[1:])``.

    Encoder: ``conv3x3(3 -> widths[0])``, then per further width a stride-2 ``conv3x3`` and a
    residual block, then ``conv1x1(-> channels)``. Decoder: the mirror (``conv1x1``, then per
    stage a residual block, a nearest 2x upsampling and a ``conv3x3``), ``conv3x3(-> 3)``.
    The latent is normalised per channel with the buffers ``mean`` / ``std`` (set from training
    data after the codec is trained), so the flow's unit-variance noise matches the latent's scale.
    """

    mean: torch.Tensor  # buffers, registered in __init__
    std: torch.Tensor

    def __init__(self, widths: Sequence[int], channels: int):
        super().__init__()
        widths = [int(w) for w in widths]
        enc: list[nn.Module] = [nn.Conv2d(3, widths[0], 3, padding=1)]
        for a, b in zip(widths[:-1], widths[1:]):
            enc += [nn.Conv2d(a, b, 3, stride=2, padding=1), _ResBlock(b)]
        enc += [
            nn.GroupNorm(8 if widths[-1] % 8 == 0 else 1, widths[-1]),
            nn.SiLU(),
            nn.Conv2d(widths[-1], channels, 1),
        ]
        self.encoder = nn.Sequential(*enc)
        rev = widths[::-1]
        dec: list[nn.Module] = [nn.Conv2d(channels, rev[0], 1)]
        for a, b in zip(rev[:-1], rev[1:]):
            dec += [_ResBlock(a), nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(a, b, 3, padding=1)]
        dec += [nn.GroupNorm(8 if rev[-1] % 8 == 0 else 1, rev[-1]), nn.SiLU(), nn.Conv2d(rev[-1], 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("mean", torch.zeros(channels))
        self.register_buffer("std", torch.ones(channels))

    def encode_raw(self, x: torch.Tensor) -> torch.Tensor:
        """``[b, 3, H, W]`` in [0, 1] -> un-normalised latent maps ``[b, C, h, w]``."""
        return self.encoder(x * 2.0 - 1.0)

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        """Un-normalised latent maps -> frames (not clamped), [0, 1] scale."""
        return (self.decoder(z) + 1.0) * 0.5


class ConvCodec(FrameCodec):
    """The learnt codec in the DC-AE slot: :class:`ConvAutoencoder` weights held by ``net``.

    ``encode`` gives ``[b, rows * cols, channels]`` (row-major tokens over the latent grid,
    normalised per channel); ``decode`` inverts it (clamped to [0, 1]). Runs under
    ``torch.inference_mode()`` unless ``net`` is in training mode.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        downsample: int,
        channels: int,
        widths: Sequence[int],
        device: str | torch.device | None = None,
    ):
        h, w = int(image_size[0]), int(image_size[1])
        if 2 ** (len(widths) - 1) != downsample:
            raise ValueError(
                f"{len(widths)} codec widths give downsampling {2 ** (len(widths) - 1)}, config says {downsample}"
            )
        if h % downsample or w % downsample:
            raise ValueError(f"image size {h}x{w} is not divisible by {downsample}")
        self.image_size = (h, w)
        self.grid = (h // downsample, w // downsample)
        self.channels = int(channels)
        with torch.device(device or "cpu"):
            self.net = ConvAutoencoder(widths, channels)
        self.net.eval()
        self.net.requires_grad_(False)

    def _grad(self):
        return contextlib.nullcontext() if self.net.training else torch.inference_mode()

    def to_tokens(self, z: torch.Tensor) -> torch.Tensor:
        b = z.shape[0]
        z = (z - self.net.mean[None, :, None, None]) / self.net.std[None, :, None, None]
        return z.reshape(b, self.channels, -1).transpose(1, 2)

    def from_tokens(self, latents: torch.Tensor) -> torch.Tensor:
        b = latents.shape[0]
        z = latents.transpose(1, 2).reshape(b, self.channels, *self.grid)
        return z * self.net.std[None, :, None, None] + self.net.mean[None, :, None, None]

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        _check_frames(frames, self.image_size)
        dev = self.net.mean.device
        with self._grad():
            return self.to_tokens(self.net.encode_raw(frames.to(dev, torch.float32))).float()

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.dim() != 3 or tuple(latents.shape[1:]) != (self.tokens, self.channels):
            raise ValueError(f"latents must have shape [b, {self.tokens}, {self.channels}], got {tuple(latents.shape)}")
        dev = self.net.mean.device
        with self._grad():
            return self.net.decode_raw(self.from_tokens(latents.to(dev, torch.float32))).float().clamp(0.0, 1.0)
