"""MST, as Epona builds it: its ``SpatialTemporalTransformer``, written by us, state-dict compatible.

Inputs of :meth:`EponaSTT.evaluate` (Epona's names in brackets):

- ``latents [b, F, L, C_vae]`` (``feature``): the DC-AE latents of the ``F`` context frames, oldest
  first, each frame's ``L = h * w`` tokens in row-major order of the latent grid ``(h, w)``
  (:attr:`EponaConfig.latent_hw`), ``C_vae = vae_emb_dim`` channels;
- ``pose_indices [b, F + 1, 2]`` (``pose_total``) and ``yaw_indices [b, F + 1, 1]`` (``yaw_total``):
  float32 *continuous* indices of each frame's ego motion relative to the previous frame, from
  :func:`~disk.models.epona.tokens.poses_to_indices` / :func:`~disk.models.epona.tokens.yaws_to_indices`
  (x, y in ``[0, vocab]``, not rounded); entries ``0 .. F-1`` belong to the context frames, entry ``F``
  is the motion to the frame being predicted, which only enters the returned ``pose_emb``.

Per frame the sequence is ``3 + L`` tokens long: yaw, pose x, pose y, then the image tokens. Each
pose scalar is divided by its vocabulary size and expanded into 512 sin/cos features at frequencies
``100 ** (i / 256)``, ``i = 0 .. 255`` (increasing: 1 to ~98), then ``Linear(512, 512) -> GELU ->
Linear(512, n_embd) -> LayerNorm`` (``yaw_projector``, ``pose_x_projector``, ``pose_y_projector``);
the image tokens go through ``Linear(C_vae, n_embd / 2) -> GELU -> Linear(n_embd / 2, n_embd) ->
LayerNorm`` (``img_projector``). A learned time embedding (``time_emb``, 50 rows) is added to every
token of a frame, aligned to the *start* of the window (frame 0 gets row 0).

Each of the ``n_layer[0]`` blocks (``causal_time_space_blocks``) is a causal-in-time attention
sub-block (``causal_time_block``: every token position attends to the same position in its own and
the earlier frames, no positional encoding) then a spatial one (``space_block``: the ``3 + L`` tokens
of a frame attend to each other, 2-D axial RoPE on the image tokens only). Both are pre-norm
(``ln1``, ``ln2``): bias-free ``query``/``key``/``value`` projections, LayerNorm of q and k over the
whole width before the split into heads (``q_norm``, ``k_norm``), bias-free ``proj``, and a bias-free
GELU MLP of ratio 4 (``mlp.0``, ``mlp.2``). There is no final norm.

Outputs: ``features`` -- the output tokens of the last frame ``[b, 3 + L, n_embd]`` (with
``sample_last=False``, those of every frame, ``[b * F, 3 + L, n_embd]``, frame-major per sample), the
condition of both DiTs; ``pose_emb`` -- the projected embeddings of the target motion, concatenated
in the order **x, y, yaw** (not the token order), ``[b, 3 * n_embd]`` (``[b * F, 3 * n_embd]``: the
motions to frames ``1 .. F``), VisDiT's pose vector.

Because the time attention is causal and the time embedding starts at frame 0, the features of a
window's first ``k`` frames do not depend on the later ones: :meth:`evaluate` accepts any
``1 <= F <= condition_frames`` and gives for ``F < condition_frames`` what Epona gives for frame
``F - 1`` of a full window (Epona itself only takes ``F == condition_frames``). With
``sample_last=True`` the last block computes only what the last frame needs (its queries in the time
attention, its spatial attention); the result is the same.

Details of the reference reproduced here, or deliberately not:

- the time mask: Epona adds a ``[condition_frames, condition_frames]`` lower-triangular 0 / -inf
  float mask; SDPA's ``is_causal=True`` is the same attention and lets the fused kernels run, so no
  mask tensor is built;
- Epona also builds a spatial mask (``mask_space``: the pose tokens not attending to the image
  tokens, plus a 0.2 / 0.1 bias towards the first two keys) but never passes it: the spatial
  attention is unmasked, here too;
- QK LayerNorm is over the whole width (``n_embd``, eps 1e-5, with bias), before the head split;
  every LayerNorm is PyTorch's default (eps 1e-5), every GELU the exact (erf) one;
- the RoPE positions of the image tokens are ``(t % h, t // h)``, not (row, column); see
  :func:`epona_rope`; its theta is 1000;
- the dropout rates are 0 as ``TrainTransformersDiT`` builds the STT (and there is no training path).
"""

from __future__ import annotations

import torch
from torch import nn

from ..layers import Rope, attention
from .config import EponaConfig

POSE_FEATURES = 512  # sin/cos features of each pose scalar (Epona's yaw_pose_emb_dim)
POSE_MAX_PERIOD = 100.0  # the highest of the pose feature frequencies (exclusive)
TIME_EMB_ROWS = 50  # rows of the learned time embedding in Epona's checkpoints
ROPE_THETA = 1000.0


def pose_features(values: torch.Tensor, dim: int = POSE_FEATURES, max_period: float = POSE_MAX_PERIOD) -> torch.Tensor:
    """``values [...]`` (a pose index over its vocabulary size, in [0, 1]) -> ``[..., dim]``:
    ``sin`` then ``cos`` of ``values * max_period ** (i / (dim / 2))``, ``i = 0 .. dim/2 - 1``."""
    half = dim // 2
    freqs = max_period ** (torch.arange(half, dtype=torch.float32, device=values.device) / half)
    args = freqs * values[..., None]
    return torch.cat((torch.sin(args), torch.cos(args)), dim=-1)


def epona_rope(
    h: int, w: int, head_dim: int, theta: float = ROPE_THETA, device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)`` ``[h * w, head_dim // 2]`` of Epona's 2-D axial RoPE of the image tokens
    (consecutive pairs of each head's channels rotate; float32).

    The first ``head_dim // 4`` pairs turn with ``a = t % h``, the last ``head_dim // 4`` with
    ``b = t // h``, at frequencies ``theta ** (-4 i / head_dim)``, for token ``t`` of the row-major
    ``(h, w)`` grid. Epona's quirk, reproduced: ``(a, b)`` is not the token's (row, column) -- the
    table is laid out as if the grid were ``w`` columns of ``h`` (for ``h = 16, w = 32``, token 16 is
    row 0, column 16, but gets ``a = 0, b = 1``). A model trained with it needs it.
    """
    if head_dim % 4:
        raise ValueError(f"Epona's 2-D RoPE needs head_dim divisible by 4, got {head_dim}")
    with torch.inference_mode(False), torch.no_grad():  # cacheable in and out of inference mode
        quarter = head_dim // 4
        freqs = 1.0 / theta ** (torch.arange(quarter, dtype=torch.float32, device=device) * 4 / head_dim)
        t = torch.arange(h * w, device=device)
        a, b = (t % h).float(), torch.div(t, h, rounding_mode="floor").float()
        ang = torch.cat((a[:, None] * freqs, b[:, None] * freqs), dim=-1)
        return torch.cos(ang), torch.sin(ang)


def _projector(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """``Linear -> GELU -> Linear -> LayerNorm``, bias-free linears (keys ``0``, ``2``, ``3``)."""
    return nn.Sequential(
        nn.Linear(d_in, d_hidden, bias=False), nn.GELU(), nn.Linear(d_hidden, d_out, bias=False), nn.LayerNorm(d_out)
    )


class _Attention(nn.Module):
    """Multi-head self-attention with bias-free projections and whole-width QK LayerNorm."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.key = nn.Linear(width, width, bias=False)
        self.query = nn.Linear(width, width, bias=False)
        self.value = nn.Linear(width, width, bias=False)
        self.proj = nn.Linear(width, width, bias=False)
        self.q_norm = nn.LayerNorm(width)
        self.k_norm = nn.LayerNorm(width)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.view(b, n, self.heads, c // self.heads).transpose(1, 2)

    def forward(
        self, x: torch.Tensor, rope: Rope = None, causal: bool = False, last_only: bool = False
    ) -> torch.Tensor:
        """``x [B, n, w]`` -> ``[B, n, w]``; ``last_only``: the output of the last query only,
        ``[B, 1, w]`` (then no mask is needed: the last position sees all)."""
        q_in = x[:, -1:] if last_only else x
        q = self._heads(self.q_norm(self.query(q_in)))
        k = self._heads(self.k_norm(self.key(x)))
        v = self._heads(self.value(x))
        return self.proj(attention(q, k, v, rope, causal=causal and not last_only))


class _Block(nn.Module):
    """Pre-norm attention + pre-norm bias-free GELU MLP (ratio 4), residual."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.ln2 = nn.LayerNorm(width)
        self.attn = _Attention(width, heads)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width, bias=False), nn.GELU(), nn.Linear(4 * width, width, bias=False)
        )

    def forward(
        self, x: torch.Tensor, rope: Rope = None, causal: bool = False, last_only: bool = False
    ) -> torch.Tensor:
        h = self.attn(self.ln1(x), rope, causal, last_only)
        x = (x[:, -1:] if last_only else x) + h
        return x + self.mlp(self.ln2(x))


class _TimeSpaceBlock(nn.Module):
    """Causal attention across frames (per token position), then attention within each frame."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.causal_time_block = _Block(width, heads)
        self.space_block = _Block(width, heads)

    def forward(self, x: torch.Tensor, rope: Rope, last_only: bool = False) -> torch.Tensor:
        """``x [b, F, n, w]`` -> ``[b, F, n, w]`` (``[b, 1, n, w]``, the last frame, if ``last_only``)."""
        b, f, n, w = x.shape
        h = x.transpose(1, 2).reshape(b * n, f, w)
        h = self.causal_time_block(h, causal=True, last_only=last_only)
        f = h.shape[1]
        h = h.reshape(b, n, f, w).transpose(1, 2).reshape(b * f, n, w)
        return self.space_block(h, rope=rope).reshape(b, f, n, w)


class EponaSTT(nn.Module):
    """Epona's MST: ``latents [b, F, L, C_vae]``, ``pose_indices [b, F+1, 2]``,
    ``yaw_indices [b, F+1, 1]`` -> ``(features [b, 3+L, n_embd], pose_emb [b, 3*n_embd])``.

    Parameter names and shapes are those of Epona's ``SpatialTemporalTransformer`` as its
    ``TrainTransformersDiT`` builds it, so the ``module.model.*`` entries of a released checkpoint
    (prefix stripped) load with ``strict=True``. Only inference is implemented (no dropout, no
    training forward); Epona's unused spatial mask is not built.
    """

    def __init__(self, cfg: EponaConfig):
        super().__init__()
        if cfg.block_size != 1:
            # Epona's evaluate() only works with one pose/yaw triple per frame (temporal_block 1)
            raise ValueError(f"EponaSTT supports block_size 1 only, got {cfg.block_size}")
        c = cfg.n_embd
        if c % 2:
            raise ValueError(f"n_embd must be even, got {c}")
        self.cfg = cfg
        self.width = c
        self.heads = cfg.n_head
        self.head_dim = c // cfg.n_head
        if self.head_dim % 4:
            raise ValueError(f"n_embd / n_head = {self.head_dim} must be divisible by 4 (2-D RoPE)")
        self.latent_hw = cfg.latent_hw
        self.img_tokens = cfg.img_token_size
        self.prefix_tokens = cfg.pose_token_size + cfg.yaw_token_size  # yaw, x, y
        self.condition_frames = cfg.condition_frames
        if not 1 <= cfg.condition_frames <= TIME_EMB_ROWS:
            raise ValueError(f"condition_frames must be in [1, {TIME_EMB_ROWS}], got {cfg.condition_frames}")

        # registration order gives the state-dict order of Epona's module
        self.time_emb = nn.Parameter(torch.randn(TIME_EMB_ROWS, c) * 0.02)
        self.img_projector = _projector(cfg.vae_emb_dim, c // 2, c)
        self.pose_x_projector = _projector(POSE_FEATURES, POSE_FEATURES, c)
        self.pose_y_projector = _projector(POSE_FEATURES, POSE_FEATURES, c)
        self.yaw_projector = _projector(POSE_FEATURES, POSE_FEATURES, c)
        self.causal_time_space_blocks = nn.ModuleList(_TimeSpaceBlock(c, cfg.n_head) for _ in range(cfg.n_layer[0]))
        self._rope: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}

    def rope(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(cos, sin)`` ``[3 + L, head_dim // 2]`` of a frame's sequence (float32, cached per
        device): identity on the three pose tokens, :func:`epona_rope` on the image tokens."""
        if device not in self._rope:
            h, w = self.latent_hw
            cos, sin = epona_rope(h, w, self.head_dim, device=device)
            with torch.inference_mode(False), torch.no_grad():
                p = self.prefix_tokens
                cos = torch.cat((cos.new_ones(p, cos.shape[1]), cos))
                sin = torch.cat((sin.new_zeros(p, sin.shape[1]), sin))
            self._rope[device] = (cos, sin)
        return self._rope[device]

    def _apply(self, fn, recurse=True):  # .to()/.cuda()/...: the cached tables follow lazily
        self._rope = {}
        return super()._apply(fn, recurse)

    # -- pose tokens ------------------------------------------------------------------------------
    def _check_poses(self, pose_indices: torch.Tensor, yaw_indices: torch.Tensor) -> None:
        if pose_indices.dim() != 3 or pose_indices.shape[-1] != 2:
            raise ValueError(f"pose_indices must have shape [b, T, 2], got {tuple(pose_indices.shape)}")
        if tuple(yaw_indices.shape) != (*pose_indices.shape[:2], 1):
            raise ValueError(
                f"yaw_indices must have shape [b, T, 1] = {(*pose_indices.shape[:2], 1)}, "
                f"got {tuple(yaw_indices.shape)}"
            )

    def pose_tokens(
        self, pose_indices: torch.Tensor, yaw_indices: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``pose_indices [b, T, 2]``, ``yaw_indices [b, T, 1]`` -> the projected (yaw, x, y)
        embeddings, each ``[b, T, n_embd]``."""
        self._check_poses(pose_indices, yaw_indices)
        cfg = self.cfg
        yaw = self.yaw_projector(pose_features(yaw_indices[..., 0].float() / cfg.yaw_vocab_size))
        x = self.pose_x_projector(pose_features(pose_indices[..., 0].float() / cfg.pose_x_vocab_size))
        y = self.pose_y_projector(pose_features(pose_indices[..., 1].float() / cfg.pose_y_vocab_size))
        return yaw, x, y

    def get_pose_emb(self, pose_indices: torch.Tensor, yaw_indices: torch.Tensor) -> torch.Tensor:
        """``pose_indices [b, T, 2]``, ``yaw_indices [b, T, 1]`` -> ``[b * T, 3 * n_embd]``: the
        (x, y, yaw) embeddings of each motion, concatenated (VisDiT's pose vector; Epona passes
        ``T = 1``, the first pose TrajDiT predicted)."""
        yaw, x, y = self.pose_tokens(pose_indices, yaw_indices)
        return torch.cat((x, y, yaw), dim=-1).reshape(-1, 3 * self.width)

    # -- the transformer --------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(
        self, latents: torch.Tensor, pose_indices: torch.Tensor, yaw_indices: torch.Tensor, sample_last: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(features, pose_emb)`` of a context window (see the module docstring for the shapes).

        ``latents [b, F, L, C_vae]`` with ``1 <= F <= condition_frames``; ``pose_indices
        [b, F + 1, 2]``, ``yaw_indices [b, F + 1, 1]``. Returns ``[b, 3 + L, n_embd]`` and
        ``[b, 3 * n_embd]`` (``sample_last``), else ``[b * F, 3 + L, n_embd]`` and
        ``[b * F, 3 * n_embd]``.
        """
        if latents.dim() != 4:
            raise ValueError(f"latents must have shape [b, F, L, C], got {tuple(latents.shape)}")
        b, f, n_img, c_vae = latents.shape
        if not 1 <= f <= self.condition_frames:
            raise ValueError(f"latents has {f} frames; must be 1 .. condition_frames = {self.condition_frames}")
        if (n_img, c_vae) != (self.img_tokens, self.cfg.vae_emb_dim):
            raise ValueError(
                f"latents must have {self.img_tokens} tokens of {self.cfg.vae_emb_dim} "
                f"channels per frame, got {n_img} x {c_vae}"
            )
        if pose_indices.dim() != 3 or tuple(pose_indices.shape[:2]) != (b, f + 1):
            raise ValueError(
                f"pose_indices must have shape [b, F + 1, 2] = {(b, f + 1, 2)}, got {tuple(pose_indices.shape)}"
            )
        yaw, px, py = self.pose_tokens(pose_indices, yaw_indices)  # each [b, F + 1, w]

        img = self.img_projector(latents)
        x = torch.cat((yaw[:, :f, None], px[:, :f, None], py[:, :f, None], img), dim=2)
        x = x + self.time_emb[:f, None, :]
        rope = self.rope(x.device)
        last = len(self.causal_time_space_blocks) - 1
        for i, block in enumerate(self.causal_time_space_blocks):
            x = block(x, rope, last_only=sample_last and i == last)
        if sample_last:
            x = x[:, -1]  # (a no-op slice when the last block already kept only it)
            pose_emb = torch.cat((px[:, -1], py[:, -1], yaw[:, -1]), dim=-1)
        else:
            x = x.reshape(b * f, *x.shape[2:])
            pose_emb = torch.cat((px[:, 1:], py[:, 1:], yaw[:, 1:]), dim=-1).reshape(b * f, -1)
        return x, pose_emb

    forward = evaluate
