"""TrajDiT: the trajectory branch, a Flux-style MM-DiT over the ``traj_len`` future poses.

- trajectory tokens: ``Linear(3 -> w)`` of the noisy normalised poses ``x [b, traj_len, 3]`` plus a
  learned position embedding;
- context stream: the MST tokens of the last frame, ``Linear(w_mst -> w)``, joined with the
  trajectory tokens in attention (sequence ``(3 + tokens) + traj_len``); 2-D axial RoPE on the
  context's image tokens, identity on the pose and trajectory tokens;
- conditioning vector (adaLN): the timestep embedding only (width ``traj_cond_dim``);
- ``traj_double`` double-stream blocks, ``traj_single`` single-stream blocks, a final adaLN layer
  ``Linear(w -> 3)`` on the trajectory tokens.

``forward(x, t, ctx)`` returns the rectified-flow velocity ``[b, traj_len, 3]``.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from .config import ModelConfig
from .layers import (DoubleStreamBlock, FinalLayer, Rope, SingleStreamBlock, TimestepEmbedder,
                     cached_rope, mmdit_trunk)
from .mst import POSE_TOKENS
from .visdit import check_t


class TrajDiT(nn.Module):
    """The trajectory branch (see the module docstring)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        w, cd = cfg.traj_width, cfg.traj_cond_dim
        self.head_dim = w // cfg.traj_heads
        self.traj_in = nn.Linear(3, w)
        self.pos_embed = nn.Parameter(torch.randn(cfg.traj_len, w) * 0.02)
        self.ctx_in = nn.Linear(cfg.mst_width, w, bias=False)
        self.time_in = TimestepEmbedder(cd)
        self.double_blocks = nn.ModuleList(
            DoubleStreamBlock(w, cfg.traj_heads, cfg.mlp_ratio, cond_dim=cd)
            for _ in range(cfg.traj_double)
        )
        self.single_blocks = nn.ModuleList(
            SingleStreamBlock(w, cfg.traj_heads, cfg.mlp_ratio, cond_dim=cd)
            for _ in range(cfg.traj_single)
        )
        self.final = FinalLayer(w, 3, cond_dim=cd)
        self._rope: Optional[tuple] = None

    def rope(self, device: torch.device) -> Rope:
        """RoPE of ``cat(ctx, traj)``: 3 pose tokens, the ctx grid, ``traj_len`` trajectory tokens."""
        if self._rope is None or self._rope[0].device != device:
            self._rope = cached_rope([POSE_TOKENS, self.cfg.grid, self.cfg.traj_len],
                                     self.head_dim, self.cfg.rope_theta, device)
        return self._rope

    def forward(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        b = x.shape[0]
        if tuple(x.shape[1:]) != (cfg.traj_len, 3):
            raise ValueError(f"x must be [b, {cfg.traj_len}, 3], got {tuple(x.shape)}")
        if tuple(ctx.shape) != (b, POSE_TOKENS + cfg.tokens, cfg.mst_width):
            raise ValueError(
                f"ctx must be [{b}, {POSE_TOKENS + cfg.tokens}, {cfg.mst_width}], got {tuple(ctx.shape)}"
            )
        t = check_t(t, b).to(x.device)
        dtype = self.traj_in.weight.dtype
        vec = self.time_in(t)
        tr = self.traj_in(x.to(dtype)) + self.pos_embed.to(dtype)
        c = self.ctx_in(ctx.to(dtype))
        rope = self.rope(x.device)
        return mmdit_trunk(self.double_blocks, self.single_blocks, self.final, tr, c, vec, rope)
