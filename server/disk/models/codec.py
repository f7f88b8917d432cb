"""Frame codecs: frames ``[b, 3, H, W]`` in [0, 1] <-> vision latents ``[b, tokens, channels]``.

- :class:`PatchCodec`: a lossless pixel patchify codec (the CPU default): each ``p x p`` patch of
  the frame is one token of ``3 * p * p`` channels, mapped to [-1, 1] by ``x * 2 - 1``.
- :class:`DCAESlotCodec`: the geometry of Epona's DC-AE f32c32 (a 16 x 32 grid of 32-channel tokens
  for a 512 x 1024 frame) without its weights, which are not available here; ``encode``/``decode``
  raise :class:`NotImplementedError`, the shape logic (``grid``, ``tokens``, ``channels``) works.
"""

from __future__ import annotations

import torch

from .base import FrameCodec


def _check_frames(frames: torch.Tensor, image_size: tuple[int, int]) -> None:
    if frames.dim() != 4 or frames.shape[1] != 3 or tuple(frames.shape[2:]) != tuple(image_size):
        raise ValueError(
            f"frames must have shape [b, 3, {image_size[0]}, {image_size[1]}], got {tuple(frames.shape)}"
        )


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
            raise ValueError(
                f"latents must have shape [b, {self.tokens}, {self.channels}], got {tuple(latents.shape)}"
            )
        b = latents.shape[0]
        (r, c), p = self.grid, self.patch
        x = ((latents.float() + 1.0) * 0.5).reshape(b, r, c, 3, p, p).permute(0, 3, 1, 4, 2, 5)
        return x.reshape(b, 3, r * p, c * p).clamp(0.0, 1.0)


class DCAESlotCodec(FrameCodec):
    """The DC-AE slot (Epona's f32c32 autoencoder): latent geometry only, no weights."""

    def __init__(self, image_size: tuple[int, int] = (512, 1024), downsample: int = 32,
                 channels: int = 32):
        h, w = int(image_size[0]), int(image_size[1])
        if h % downsample or w % downsample:
            raise ValueError(f"image size {h}x{w} is not divisible by {downsample}")
        self.image_size = (h, w)
        self.grid = (h // downsample, w // downsample)
        self.channels = int(channels)

    def _unavailable(self) -> NotImplementedError:
        return NotImplementedError(
            "the DC-AE f32c32 codec weights are not available in this project; the 'epona' "
            "configuration only provides the latent geometry "
            f"({self.grid[0]}x{self.grid[1]} tokens x {self.channels} channels). Use the 'tiny' "
            "configuration (PatchCodec) to encode or decode frames."
        )

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        raise self._unavailable()

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        raise self._unavailable()
