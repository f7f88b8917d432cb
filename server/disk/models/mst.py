"""MST: the multimodal spatio-temporal transformer that encodes the context window.

Per frame the sequence is ``3 + tokens`` long: three pose tokens (yaw, x, y of that frame's ego
motion from the previous frame, each quantised to an index and embedded with its own
``nn.Embedding``, see :mod:`disk.models.config`) followed by the image tokens
(``Linear(latent channels -> width)``). A learned frame (time) embedding is added to every token of
a frame, aligned to the end of the window (the current frame always gets the last one).

Each block is a causal-in-time attention sub-block (every token position attends to the same
position in itself and the earlier frames) followed by a spatial attention sub-block (the tokens of
one frame attend to each other, 2-D axial RoPE on the image tokens); both are pre-norm attention
(QK-LayerNorm) + GELU MLP (ratio 4), about ``12 w^2`` parameters each.

With ``mst_frames`` set, only the latest ``mst_frames`` frames of the window are read (the tiny
model: 4 of 10, 0.8 s of history at 5 Hz, enough for the ego's speed and its changes).

The output is the final-normed tokens of the last frame, ``[b, 3 + tokens, width]``. Because only
the last frame is read out, the spatial sub-block of the last block runs on the last frame alone
(the result is the same).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from .config import ModelConfig, PoseQuant
from .layers import MLP, QKNorm, Rope, attention, cached_rope, sinusoidal_embedding, split_heads

POSE_TOKENS = 3  # yaw, x, y
POSE_CONT_FEATURES = 32  # sin/cos features of each pose component (besides its quantised embedding)


def quantize(v: torch.Tensor, q: PoseQuant) -> torch.Tensor:
    """Physical values -> indices in ``[0, q.bins - 1]`` (uniform over ``[q.lo, q.hi]``, clamped)."""
    u = (v.float() - q.lo) / (q.hi - q.lo) * (q.bins - 1)
    return u.round().clamp(0, q.bins - 1).long()


class AttnSubBlock(nn.Module):
    """Pre-norm self-attention (QK-LayerNorm) + pre-norm GELU MLP, residual."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(width, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.qk_norm = QKNorm(width // heads, "layer")
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width, eps=1e-6)
        self.mlp = MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, rope: Rope = None, causal: bool = False) -> torch.Tensor:
        q, k, v = split_heads(self.qkv(self.norm1(x)), self.heads)
        q, k = self.qk_norm(q, k)
        x = x + self.proj(attention(q, k, v, rope, causal=causal))
        return x + self.mlp(self.norm2(x))


class MSTBlock(nn.Module):
    """Causal temporal attention then spatial attention."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.temporal = AttnSubBlock(width, heads, mlp_ratio)
        self.spatial = AttnSubBlock(width, heads, mlp_ratio)

    def forward(self, x: torch.Tensor, rope: Rope, last_only: bool = False) -> torch.Tensor:
        """``x [b, T, L, w]`` -> ``[b, T, L, w]`` (``[b, 1, L, w]``, the last frame, if ``last_only``)."""
        b, t, n, w = x.shape
        h = x.permute(0, 2, 1, 3).reshape(b * n, t, w)
        h = self.temporal(h, causal=True)
        h = h.reshape(b, n, t, w).permute(0, 2, 1, 3)
        if last_only:
            h = h[:, -1:]
            t = 1
        h = self.spatial(h.reshape(b * t, n, w), rope=rope)
        return h.reshape(b, t, n, w)


class MST(nn.Module):
    """``latents [b, T, tokens, C]``, ``poses [b, T, 3]`` (physical x, y, yaw) ->
    last-frame tokens ``[b, 3 + tokens, width]``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.mst_width
        self.grid = cfg.grid
        self.head_dim = w // cfg.mst_heads
        self.yaw_embed = nn.Embedding(cfg.pose_yaw.bins, w)
        self.x_embed = nn.Embedding(cfg.pose_x.bins, w)
        self.y_embed = nn.Embedding(cfg.pose_y.bins, w)
        # beside the quantised embedding, a continuous encoding of each pose component (its value
        # scaled to [-1, 1] over the quantiser's range, and sin/cos features of it): neighbouring
        # bins then share what they learn, which a small training budget needs
        self.pose_cont = nn.ModuleList(nn.Linear(POSE_CONT_FEATURES + 1, w) for _ in range(3))
        self.img_in = nn.Linear(cfg.latent_channels, w)
        self.frame_embed = nn.Parameter(torch.randn(cfg.context_frames, w) * 0.02)
        self.blocks = nn.ModuleList(MSTBlock(w, cfg.mst_heads, cfg.mlp_ratio) for _ in range(cfg.mst_depth))
        self.norm_out = nn.LayerNorm(w, eps=1e-6)
        self._rope: tuple | None = None

    def rope(self, device: torch.device) -> Rope:
        """RoPE of a frame's sequence (3 pose tokens without position, then the image grid)."""
        if self._rope is None or self._rope[0].device != device:
            self._rope = cached_rope([POSE_TOKENS, self.grid], self.head_dim, self.cfg.rope_theta, device)
        return self._rope

    def embed(self, latents: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """The input tokens ``[b, T, 3 + tokens, w]``."""
        cfg = self.cfg
        x, y, yaw = poses.unbind(-1)
        quantised = (
            self.yaw_embed(quantize(yaw, cfg.pose_yaw)),
            self.x_embed(quantize(x, cfg.pose_x)),
            self.y_embed(quantize(y, cfg.pose_y)),
        )
        toks = []
        pose_cont = cast(Sequence[nn.Linear], self.pose_cont)
        for emb, v, q, lin in zip(quantised, (yaw, x, y), (cfg.pose_yaw, cfg.pose_x, cfg.pose_y), pose_cont):
            vn = (2.0 * (v.float() - q.lo) / (q.hi - q.lo) - 1.0).clamp(-1.5, 1.5)
            feats = torch.cat((vn.unsqueeze(-1), sinusoidal_embedding(vn, POSE_CONT_FEATURES, scale=10.0)), dim=-1)
            toks.append(emb + lin(feats.to(lin.weight.dtype)))
        pose_tok = torch.stack(toks, dim=2)
        img_tok = self.img_in(latents.to(self.img_in.weight.dtype))
        tok = torch.cat((pose_tok.to(img_tok.dtype), img_tok), dim=2)
        t = latents.shape[1]
        return tok + self.frame_embed[-t:].to(tok.dtype)[None, :, None, :]

    def forward(self, latents: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        if latents.dim() != 4 or tuple(latents.shape[2:]) != (cfg.tokens, cfg.latent_channels):
            raise ValueError(f"latents must be [b, T, {cfg.tokens}, {cfg.latent_channels}], got {tuple(latents.shape)}")
        b, t = latents.shape[:2]
        if tuple(poses.shape) != (b, t, 3):
            raise ValueError(f"poses must be [{b}, {t}, 3], got {tuple(poses.shape)}")
        if not 1 <= t <= cfg.context_frames:
            raise ValueError(f"the context has {t} frames, the MST takes 1..{cfg.context_frames}")
        if cfg.mst_frames and t > cfg.mst_frames:  # the MST reads the latest mst_frames frames
            latents, poses = latents[:, -cfg.mst_frames :], poses[:, -cfg.mst_frames :]
        x = self.embed(latents, poses)
        rope = self.rope(x.device)
        for i, blk in enumerate(self.blocks):
            x = blk(x, rope, last_only=(i == len(self.blocks) - 1))
        return self.norm_out(x[:, -1])
