"""TrajDiT: the trajectory branch, a Flux-style MM-DiT over the ``traj_len`` future poses.

- trajectory tokens: ``Linear(3 -> w)`` of the noisy normalised poses ``x [b, traj_len, 3]`` plus a
  learned position embedding;
- context stream: the MST tokens of the last frame, ``Linear(w_mst -> w)``, joined with the
  trajectory tokens in attention (sequence ``(3 + tokens) + traj_len``); 2-D axial RoPE on the
  context's image tokens, identity on the pose and trajectory tokens;
- conditioning vector (adaLN): the timestep embedding only (width ``traj_cond_dim``);
- ``traj_double`` double-stream blocks, ``traj_single`` single-stream blocks, a final adaLN layer
  ``Linear(w -> 3)`` on the trajectory tokens.

With ``traj_target = "cv_residual"`` the constant-velocity poses (``prior [b, traj_len, 3]``,
normalised) are read too (``Linear(3 -> w)`` added to the trajectory tokens), and the head predicts
the clean poses as ``prior + scale * output`` (``scale`` from ``traj_residual_scale``, linear in
the horizon, in normalised units).

With ``traj_motion = n`` TrajDiT also reads the features of the context's latest ``n``
frame-to-frame motions, unquantised (``motion [b, n, 3]``, :func:`disk.models.poses.motion_features`):
``Linear(3n -> cd), SiLU, Linear(cd -> cd)``, the last layer zero at initialisation, added to the
timestep embedding (the adaLN conditioning of every block), so a checkpoint without it is extended
without changing what it computes.

``forward(x, t, ctx[, prior[, motion]])`` returns the head's output ``[b, traj_len, 3]``: the rectified-flow
velocity, or with ``cv_residual`` the predicted clean (normalised) poses.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .layers import (
    DoubleStreamBlock,
    FinalLayer,
    Rope,
    SingleStreamBlock,
    TimestepEmbedder,
    TrunkNetwork,
    cached_rope,
    state_tensor,
)
from .mst import POSE_TOKENS
from .poses import X_RANGE, Y_SCALE, YAW_SCALE
from .visdit import check_t


class TrajDiT(TrunkNetwork):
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
            DoubleStreamBlock(w, cfg.traj_heads, cfg.mlp_ratio, cond_dim=cd) for _ in range(cfg.traj_double)
        )
        self.single_blocks = nn.ModuleList(
            SingleStreamBlock(w, cfg.traj_heads, cfg.mlp_ratio, cond_dim=cd) for _ in range(cfg.traj_single)
        )
        self.final = FinalLayer(w, 3, cond_dim=cd)
        if cfg.traj_target == "cv_residual":
            self.prior_in = nn.Linear(3, w)
        if cfg.traj_motion:
            last = nn.Linear(cd, cd)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.motion_in = nn.Sequential(nn.Linear(3 * cfg.traj_motion, cd), nn.SiLU(), last)
        self._scale: torch.Tensor | None = None
        self._rope: tuple | None = None

    def rope(self, device: torch.device) -> Rope:
        """RoPE of ``cat(ctx, traj)``: 3 pose tokens, the ctx grid, ``traj_len`` trajectory tokens."""
        if self._rope is None or self._rope[0].device != device:
            self._rope = cached_rope(
                [POSE_TOKENS, self.cfg.grid, self.cfg.traj_len], self.head_dim, self.cfg.rope_theta, device
            )
        return self._rope

    def _embed(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        ctx: torch.Tensor,
        prior: torch.Tensor | None,
        motion: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Checked inputs -> the trajectory tokens, the adaLN vector and what the output needs besides
        the trunk (``prior`` with ``cv_residual``)."""
        cfg = self.cfg
        b = x.shape[0]
        if tuple(x.shape[1:]) != (cfg.traj_len, 3):
            raise ValueError(f"x must be [b, {cfg.traj_len}, 3], got {tuple(x.shape)}")
        if tuple(ctx.shape) != (b, POSE_TOKENS + cfg.tokens, cfg.mst_width):
            raise ValueError(f"ctx must be [{b}, {POSE_TOKENS + cfg.tokens}, {cfg.mst_width}], got {tuple(ctx.shape)}")
        t = check_t(t, b).to(x.device)
        dtype = self.traj_in.weight.dtype
        vec = self.time_in(t)
        if cfg.traj_motion:
            if motion is None or tuple(motion.shape) != (b, cfg.traj_motion, 3):
                raise ValueError(
                    f"motion must be [{b}, {cfg.traj_motion}, 3] with traj_motion, got "
                    f"{None if motion is None else tuple(motion.shape)}"
                )
            vec = vec + self.motion_in(motion.to(dtype).reshape(b, -1))
        tr = self.traj_in(x.to(dtype)) + self.pos_embed.to(dtype)
        extra: dict[str, torch.Tensor] = {}
        if cfg.traj_target == "cv_residual":
            if prior is None or tuple(prior.shape) != tuple(x.shape):
                raise ValueError(
                    f"prior must be [{b}, {cfg.traj_len}, 3] with cv_residual, got "
                    f"{None if prior is None else tuple(prior.shape)}"
                )
            tr = tr + self.prior_in(prior.to(dtype))
            extra["prior"] = prior
        return tr, vec, extra

    def probe(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        ctx: torch.Tensor,
        prior: torch.Tensor | None = None,
        motion: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The first double block's modulated trajectory tokens ``[b, traj_len, traj_width]``, float32
        (TeaCache's indicator; no attention runs)."""
        tr, vec, _ = self._embed(x, t, ctx, prior, motion)
        return self._trunk_probe(tr, vec)

    def head(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        ctx: torch.Tensor,
        prior: torch.Tensor | None = None,
        motion: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """The inputs and the first double-stream block: the trunk state
        (:mod:`disk.models.layers`), with ``prior`` under ``cv_residual``."""
        tr, vec, extra = self._embed(x, t, ctx, prior, motion)
        c = self.ctx_in(ctx.to(self.traj_in.weight.dtype))
        return {**self._trunk_head(tr, c, vec), **extra}

    def final_layer_module(self) -> nn.Module:
        return self.final

    def _output(self, out: torch.Tensor, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """The final layer's output -> the head's output (with ``cv_residual``: prior + scale * out)."""
        if self.cfg.traj_target != "cv_residual":
            return out
        prior = state_tensor(state, "prior")
        if self._scale is None or self._scale.device != out.device:
            self._scale = residual_scale(self.cfg).to(out.device)
        return prior.to(out.dtype) + self._scale.to(out.dtype) * out

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        ctx: torch.Tensor,
        prior: torch.Tensor | None = None,
        motion: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.rest(self.head(x, t, ctx, prior, motion))["out"]


def residual_scale(cfg: ModelConfig) -> torch.Tensor:
    """``[traj_len, 3]``: the unit of TrajDiT's correction to the constant-velocity poses, in
    normalised pose units (``traj_residual_scale`` at the last horizon, linear in the horizon)."""
    sx, sy, syaw = cfg.traj_residual_scale
    unit = torch.tensor([2.0 * sx / X_RANGE, sy / Y_SCALE, syaw / YAW_SCALE])
    ramp = torch.arange(1, cfg.traj_len + 1, dtype=torch.float32) / cfg.traj_len
    return ramp[:, None] * unit[None, :]
