"""VisDiT: the vision branch, a Flux-style MM-DiT that predicts the next frame's latent velocity.

- image tokens: ``Linear(latent channels -> w)`` of the noisy latent ``x [b, tokens, C]``;
- context stream: the MST tokens of the last frame, ``Linear(w_mst -> w)``, joining the image
  tokens in joint attention (sequence ``(3 + tokens) + tokens``); 2-D axial RoPE on the image tokens
  of both streams (the same grid), identity on the 3 pose tokens;
- conditioning vector (adaLN): ``TimestepEmbedder(t) + MLP(pose embedding)``, the pose embedding
  being sinusoidal features of each of the 3 normalised pose components (the first predicted pose);
- ``vis_double`` double-stream blocks, then ``vis_single`` single-stream blocks on the joint
  sequence, then a final adaLN layer ``Linear(w -> C)`` on the image tokens.

With ``vis_residual`` the last context latent (``last [b, tokens, C]``) is read too, token by token
(``Linear(C -> w)`` added to the image tokens), and the head's output is a correction to it.

``forward(x, t, ctx, pose[, last])`` returns the head's output ``[b, tokens, C]``: the rectified-flow
velocity (data - noise) or, with ``vis_target = "data"``, the clean latent (``last`` + correction
with ``vis_residual``).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .layers import (
    DoubleStreamBlock,
    FinalLayer,
    MLPEmbedder,
    Rope,
    SingleStreamBlock,
    TimestepEmbedder,
    TrunkNetwork,
    cached_rope,
    sinusoidal_embedding,
    state_tensor,
)
from .mst import POSE_TOKENS

POSE_FREQ_DIM = 64  # sinusoidal features per pose component
POSE_FREQ_SCALE = 100.0  # normalised poses are O(1): frequencies 100 .. 0.01 rad per unit


def check_t(t: torch.Tensor, b: int) -> torch.Tensor:
    """``t`` as a float tensor ``[b]`` (a scalar is broadcast)."""
    t = torch.as_tensor(t)
    if t.dim() == 0:
        t = t.expand(b)
    if tuple(t.shape) != (b,):
        raise ValueError(f"t must have shape [{b}], got {tuple(t.shape)}")
    return t


class VisDiT(TrunkNetwork):
    """The vision branch (see the module docstring)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.vis_width
        self.head_dim = w // cfg.vis_heads
        self.img_in = nn.Linear(cfg.latent_channels, w)
        self.ctx_in = nn.Linear(cfg.mst_width, w, bias=False)
        self.time_in = TimestepEmbedder(w)
        self.pose_in = MLPEmbedder(3 * POSE_FREQ_DIM, w)
        self.double_blocks = nn.ModuleList(
            DoubleStreamBlock(w, cfg.vis_heads, cfg.mlp_ratio) for _ in range(cfg.vis_double)
        )
        self.single_blocks = nn.ModuleList(
            SingleStreamBlock(w, cfg.vis_heads, cfg.mlp_ratio) for _ in range(cfg.vis_single)
        )
        self.final = FinalLayer(w, cfg.latent_channels)
        if cfg.vis_residual:
            self.last_in = nn.Linear(cfg.latent_channels, w)
        self._rope: tuple | None = None

    def rope(self, device: torch.device) -> Rope:
        """RoPE of ``cat(ctx, img)``: 3 pose tokens (identity), the ctx grid, the image grid."""
        if self._rope is None or self._rope[0].device != device:
            g = self.cfg.grid
            self._rope = cached_rope([POSE_TOKENS, g, g], self.head_dim, self.cfg.rope_theta, device)
        return self._rope

    def _embed(
        self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, pose: torch.Tensor, last: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Checked inputs -> the image tokens, the adaLN vector and what the output needs besides
        the trunk (``last`` with ``vis_residual``)."""
        cfg = self.cfg
        b = x.shape[0]
        if tuple(x.shape[1:]) != (cfg.tokens, cfg.latent_channels):
            raise ValueError(f"x must be [b, {cfg.tokens}, {cfg.latent_channels}], got {tuple(x.shape)}")
        if tuple(ctx.shape) != (b, POSE_TOKENS + cfg.tokens, cfg.mst_width):
            raise ValueError(f"ctx must be [{b}, {POSE_TOKENS + cfg.tokens}, {cfg.mst_width}], got {tuple(ctx.shape)}")
        if tuple(pose.shape) != (b, 3):
            raise ValueError(f"pose must be [{b}, 3], got {tuple(pose.shape)}")
        t = check_t(t, b).to(x.device)
        dtype = self.img_in.weight.dtype
        pose_feat = sinusoidal_embedding(pose, POSE_FREQ_DIM, scale=POSE_FREQ_SCALE).reshape(b, -1)
        vec = self.time_in(t) + self.pose_in(pose_feat.to(dtype))
        img = self.img_in(x.to(dtype))
        extra: dict[str, torch.Tensor] = {}
        if cfg.vis_residual:
            if last is None or tuple(last.shape) != tuple(x.shape):
                raise ValueError(
                    f"last must be [{b}, {cfg.tokens}, {cfg.latent_channels}] with "
                    f"vis_residual, got {None if last is None else tuple(last.shape)}"
                )
            img = img + self.last_in(last.to(dtype))
            extra["last"] = last
        return img, vec, extra

    def probe(
        self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, pose: torch.Tensor, last: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The first double block's modulated image tokens ``[b, tokens, vis_width]``, float32
        (TeaCache's indicator; no attention runs)."""
        img, vec, _ = self._embed(x, t, ctx, pose, last)
        return self._trunk_probe(img, vec)

    def head(
        self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, pose: torch.Tensor, last: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """The inputs and the first double-stream block: the trunk state
        (:mod:`disk.models.layers`), with ``last`` under ``vis_residual``."""
        img, vec, extra = self._embed(x, t, ctx, pose, last)
        c = self.ctx_in(ctx.to(self.img_in.weight.dtype))
        return {**self._trunk_head(img, c, vec), **extra}

    def final_layer_module(self) -> nn.Module:
        return self.final

    def _output(self, out: torch.Tensor, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """The final layer's output -> the head's output (with ``vis_residual``: last + out)."""
        if not self.cfg.vis_residual:
            return out
        return state_tensor(state, "last").to(out.dtype) + out

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, pose: torch.Tensor, last: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.rest(self.head(x, t, ctx, pose, last))["out"]
