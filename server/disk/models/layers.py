"""Shared building blocks of the neural world model (MST, VisDiT, TrajDiT).

Everything here is plain PyTorch written for this project:

- :func:`sinusoidal_embedding` and :class:`MLPEmbedder` / :class:`TimestepEmbedder`: scalar -> vector
  embeddings (timesteps, poses);
- :class:`QKNorm`: per-head normalisation of queries and keys (RMSNorm or LayerNorm);
- :func:`axial_rope` / :func:`sequence_rope` / :func:`apply_rope`: 2-D axial rotary position
  embedding on image tokens laid out on a ``(rows, cols)`` grid; other tokens get the identity;
- :func:`attention`: multi-head attention through ``F.scaled_dot_product_attention``;
- :class:`Modulation` / :func:`modulate`: adaLN shift/scale/gate from a conditioning vector;
- :class:`DoubleStreamBlock` and :class:`SingleStreamBlock`: Flux-style MM-DiT blocks;
- :class:`FinalLayer`: adaLN-modulated output projection;
- :func:`mmdit_trunk` and its pieces :func:`trunk_probe`, :func:`trunk_head`, :func:`trunk_rest`,
  :func:`trunk_finish` (the partial calls of the caching step policies), :class:`TrunkNetwork`.

Initialisation is PyTorch's default (small uniform, fan-in scaled) everywhere; nothing is
zero-initialised, so a network with random weights gives a non-trivial output.

Tensor layout: tokens are ``[B, L, width]``; inside attention ``[B, heads, L, head_dim]``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

Rope = tuple[torch.Tensor, torch.Tensor] | None  # (cos, sin), each [L, head_dim // 2]


# -- scalar embeddings ----------------------------------------------------------------------------
def sinusoidal_embedding(x: torch.Tensor, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> torch.Tensor:
    """``x [...]`` -> ``[..., dim]`` sin/cos features of ``scale * x`` (frequencies 1 .. 1/max_period).

    With the default ``scale = 1000`` this is the DiT/Flux timestep embedding for ``t in [0, 1]``.
    """
    if dim % 2:
        raise ValueError(f"embedding dim must be even, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    args = (scale * x.float()).unsqueeze(-1) * freqs
    return torch.cat((torch.cos(args), torch.sin(args)), dim=-1)


class MLPEmbedder(nn.Module):
    """``Linear(in, hidden) -> SiLU -> Linear(hidden, hidden)``."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.in_layer = nn.Linear(in_dim, hidden)
        self.out_layer = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_layer(F.silu(self.in_layer(x)))


class TimestepEmbedder(nn.Module):
    """``t [B]`` in [0, 1] -> ``[B, hidden]``: sinusoidal features (``freq_dim``) then an MLP."""

    def __init__(self, hidden: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = MLPEmbedder(freq_dim, hidden)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        emb = sinusoidal_embedding(t, self.freq_dim)
        return self.mlp(emb.to(self.mlp.in_layer.weight.dtype))


# -- normalisation --------------------------------------------------------------------------------
class RMSNorm(nn.Module):
    """RMSNorm with a learned scale, computed in float32."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.scale = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * self.scale.float()).to(x.dtype)


class QKNorm(nn.Module):
    """Normalises queries and keys per head (``kind``: ``"rms"`` as Flux, ``"layer"`` as Epona's MST)."""

    def __init__(self, head_dim: int, kind: str = "rms"):
        super().__init__()
        if kind == "rms":
            self.q_norm: nn.Module = RMSNorm(head_dim)
            self.k_norm: nn.Module = RMSNorm(head_dim)
        elif kind == "layer":
            self.q_norm = nn.LayerNorm(head_dim, eps=1e-6)
            self.k_norm = nn.LayerNorm(head_dim, eps=1e-6)
        else:
            raise ValueError(f"unknown QK norm kind {kind!r}")

    def forward(self, q: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q_norm(q), self.k_norm(k)


# -- rotary position embedding --------------------------------------------------------------------
def axial_rope(
    rows: int, cols: int, head_dim: int, theta: float = 10000.0, device: torch.device | str | None = None
) -> torch.Tensor:
    """Rotation angles ``[rows * cols, head_dim // 2]`` of a 2-D axial RoPE, tokens in row-major order.

    The first half of the rotated pairs turns with the row index, the second half with the column
    index (``head_dim // 4`` frequencies per axis, ``theta ** (-2i / (head_dim / 2))``).
    """
    if head_dim % 4:
        raise ValueError(f"2-D axial RoPE needs head_dim divisible by 4, got {head_dim}")
    quarter = head_dim // 4
    freqs = theta ** (-torch.arange(quarter, dtype=torch.float32, device=device) / quarter)
    r = torch.arange(rows, dtype=torch.float32, device=device)
    c = torch.arange(cols, dtype=torch.float32, device=device)
    ang_r = (r[:, None] * freqs)[:, None, :].expand(rows, cols, quarter)
    ang_c = (c[:, None] * freqs)[None, :, :].expand(rows, cols, quarter)
    return torch.cat((ang_r, ang_c), dim=-1).reshape(rows * cols, 2 * quarter)


def sequence_rope(
    segments: Sequence[int | tuple[int, int]],
    head_dim: int,
    theta: float = 10000.0,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)`` ``[L, head_dim // 2]`` of a sequence made of segments, in order.

    A segment is an ``int`` n (n tokens without position: identity rotation) or a ``(rows, cols)``
    grid of image tokens (axial RoPE).
    """
    parts = []
    for seg in segments:
        if isinstance(seg, int):
            parts.append(torch.zeros(seg, head_dim // 2, device=device))
        else:
            parts.append(axial_rope(seg[0], seg[1], head_dim, theta, device))
    ang = torch.cat(parts, dim=0)
    return torch.cos(ang), torch.sin(ang)


def cached_rope(
    segments: Sequence[int | tuple[int, int]], head_dim: int, theta: float, device: torch.device | str | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sequence_rope` built outside inference mode and without autograd, so that a table
    cached by a module can be used both under ``torch.inference_mode()`` and in training."""
    with torch.inference_mode(False), torch.no_grad():
        return sequence_rope(segments, head_dim, theta, device)


def apply_rope(x: torch.Tensor, rope: Rope) -> torch.Tensor:
    """Rotates consecutive pairs of the last axis of ``x [B, H, L, D]`` (computed in float32)."""
    if rope is None:
        return x
    cos, sin = rope
    xf = x.float().reshape(*x.shape[:-1], -1, 2)
    x0, x1 = xf[..., 0], xf[..., 1]
    out = torch.stack((x0 * cos - x1 * sin, x0 * sin + x1 * cos), dim=-1)
    return out.reshape(x.shape).to(x.dtype)


# -- attention ------------------------------------------------------------------------------------
def split_heads(qkv: torch.Tensor, heads: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[B, L, 3 * width]`` -> q, k, v each ``[B, heads, L, head_dim]``."""
    b, n, c3 = qkv.shape
    qkv = qkv.view(b, n, 3, heads, c3 // (3 * heads)).permute(2, 0, 3, 1, 4)
    return qkv[0], qkv[1], qkv[2]


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rope: Rope = None, causal: bool = False
) -> torch.Tensor:
    """Scaled dot-product attention of ``[B, H, L, D]`` q/k/v (RoPE on q and k) -> ``[B, L, H * D]``."""
    q, k = apply_rope(q, rope), apply_rope(k, rope)
    if q.dtype != v.dtype:  # RoPE/QK-norm may have changed the dtype under autocast
        q, k = q.to(v.dtype), k.to(v.dtype)
    out = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
    b, h, n, d = out.shape
    return out.transpose(1, 2).reshape(b, n, h * d)


class MLP(nn.Sequential):
    """``Linear(w, r*w) -> GELU(tanh) -> Linear(r*w, w)``."""

    def __init__(self, width: int, ratio: float = 4.0, bias: bool = True):
        hidden = int(width * ratio)
        super().__init__(
            nn.Linear(width, hidden, bias=bias), nn.GELU(approximate="tanh"), nn.Linear(hidden, width, bias=bias)
        )


# -- adaLN ----------------------------------------------------------------------------------------
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``(1 + scale) * x + shift`` with ``shift``/``scale`` ``[B, width]`` broadcast over tokens."""
    return x * (1.0 + scale[:, None]) + shift[:, None]


class Modulation(nn.Module):
    """``SiLU -> Linear(cond_dim, n * width)``, split into ``n`` chunks ``[B, width]``.

    ``n = 6``: (shift, scale, gate) for attention then MLP; ``n = 3``: one (shift, scale, gate).
    """

    def __init__(self, cond_dim: int, width: int, n: int):
        super().__init__()
        self.n = n
        self.lin = nn.Linear(cond_dim, n * width)

    def forward(self, vec: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.lin(F.silu(vec)).chunk(self.n, dim=-1)


def _norm(width: int) -> nn.LayerNorm:
    return nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)


class _Stream(nn.Module):
    """The per-stream weights of a :class:`DoubleStreamBlock`."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, cond_dim: int, qkv_bias: bool):
        super().__init__()
        self.mod = Modulation(cond_dim, width, 6)
        self.norm1 = _norm(width)
        self.qkv = nn.Linear(width, 3 * width, bias=qkv_bias)
        self.qk_norm = QKNorm(width // heads, "rms")
        self.proj = nn.Linear(width, width)
        self.norm2 = _norm(width)
        self.mlp = MLP(width, mlp_ratio)


class DoubleStreamBlock(nn.Module):
    """Flux-style double-stream block: ``img`` and ``ctx`` streams with their own modulation,
    qkv, output projection and MLP; one joint attention over ``cat(ctx, img)``."""

    def __init__(
        self, width: int, heads: int, mlp_ratio: float = 4.0, cond_dim: int | None = None, qkv_bias: bool = True
    ):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} not divisible by heads {heads}")
        self.heads = heads
        cond_dim = cond_dim or width
        self.img = _Stream(width, heads, mlp_ratio, cond_dim, qkv_bias)
        self.ctx = _Stream(width, heads, mlp_ratio, cond_dim, qkv_bias)

    @staticmethod
    def _modulated(s: _Stream, x: torch.Tensor, mod: Sequence[torch.Tensor]) -> torch.Tensor:
        return modulate(s.norm1(x), mod[0], mod[1])

    def _qkv(self, s: _Stream, h: torch.Tensor):
        q, k, v = split_heads(s.qkv(h), self.heads)
        q, k = s.qk_norm(q, k)
        return q, k, v

    def modulated_input(self, img: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        """The ``img`` stream's timestep-modulated input ``modulate(norm1(img), shift, scale)``, what
        its attention's qkv projection reads (no attention computed): TeaCache's indicator."""
        return self._modulated(self.img, img, self.img.mod(vec))

    @staticmethod
    def _finish(s: _Stream, x: torch.Tensor, attn: torch.Tensor, mod: Sequence[torch.Tensor]):
        _, _, g1, sh2, sc2, g2 = mod
        x = x + g1[:, None] * s.proj(attn)
        return x + g2[:, None] * s.mlp(modulate(s.norm2(x), sh2, sc2))

    def forward(
        self, img: torch.Tensor, ctx: torch.Tensor, vec: torch.Tensor, rope: Rope = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``img [B, Li, w]``, ``ctx [B, Lc, w]``, ``vec [B, cond_dim]``; ``rope`` covers
        ``cat(ctx, img)``. Returns the updated ``(img, ctx)``."""
        im, cm = self.img.mod(vec), self.ctx.mod(vec)
        iq, ik, iv = self._qkv(self.img, self._modulated(self.img, img, im))
        cq, ck, cv = self._qkv(self.ctx, self._modulated(self.ctx, ctx, cm))
        q, k, v = (torch.cat(p, dim=2) for p in ((cq, iq), (ck, ik), (cv, iv)))
        a = attention(q, k, v, rope)
        lc = ctx.shape[1]
        img = self._finish(self.img, img, a[:, lc:], im)
        ctx = self._finish(self.ctx, ctx, a[:, :lc], cm)
        return img, ctx


class SingleStreamBlock(nn.Module):
    """Flux-style single-stream block: one fused ``Linear(w, 3w + r*w)`` for qkv and the MLP input,
    attention and MLP in parallel, one output ``Linear(w + r*w, w)``; modulation shift/scale/gate."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, cond_dim: int | None = None):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} not divisible by heads {heads}")
        self.heads = heads
        self.width = width
        self.mlp_hidden = int(width * mlp_ratio)
        self.mod = Modulation(cond_dim or width, width, 3)
        self.norm = _norm(width)
        self.linear1 = nn.Linear(width, 3 * width + self.mlp_hidden)
        self.qk_norm = QKNorm(width // heads, "rms")
        self.act = nn.GELU(approximate="tanh")
        self.linear2 = nn.Linear(width + self.mlp_hidden, width)

    def forward(self, x: torch.Tensor, vec: torch.Tensor, rope: Rope = None) -> torch.Tensor:
        shift, scale, gate = self.mod(vec)
        h = self.linear1(modulate(self.norm(x), shift, scale))
        qkv, mlp = h.split((3 * self.width, self.mlp_hidden), dim=-1)
        q, k, v = split_heads(qkv, self.heads)
        q, k = self.qk_norm(q, k)
        a = attention(q, k, v, rope)
        return x + gate[:, None] * self.linear2(torch.cat((a, self.act(mlp)), dim=-1))


class FinalLayer(nn.Module):
    """``LayerNorm -> adaLN (shift, scale) -> Linear(w, out)``."""

    def __init__(self, width: int, out_dim: int, cond_dim: int | None = None):
        super().__init__()
        self.norm = _norm(width)
        self.mod = Modulation(cond_dim or width, width, 2)
        self.linear = nn.Linear(width, out_dim)

    def forward(self, x: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        shift, scale = self.mod(vec)
        return self.linear(modulate(self.norm(x), shift, scale))


# -- the MM-DiT trunk, whole or in pieces -----------------------------------------------------------
# The trunk shared by VisDiT and TrajDiT (ours and Epona's): double-stream blocks over (x, ctx), then
# single-stream blocks over ``cat(ctx, x)``, then the final adaLN layer on the ``x`` tokens. The
# blocks and ``final`` are any modules with the call signatures of :class:`DoubleStreamBlock`
# (and its ``modulated_input``), :class:`SingleStreamBlock` and :class:`FinalLayer` (Epona's own
# layers among them). Step policies that cache need it in pieces, and the whole trunk is those
# pieces in a row, so that a pieced evaluation is the whole one by construction:
#
# - :func:`trunk_probe`: the first double block's modulated ``x`` input (TeaCache's indicator);
# - :func:`trunk_head`: the first double block; its state carries the ``x`` stream's residual
#   (FirstBlockCache's indicator);
# - :func:`trunk_rest`: the other blocks and the final layer; also the residual of those blocks;
# - :func:`trunk_finish`: the final layer on ``x`` + a (cached) residual of the other blocks.
#
# A trunk state is a dict of batch-first tensors: ``x`` and ``ctx`` (the streams after the first
# double block), ``vec`` (the adaLN vector) and ``residual`` (float32: the first block's output
# minus its input on the ``x`` stream). The RoPE table is not in it (it is the same for every
# sample): the caller passes it again. :class:`TrunkNetwork` gives a network these as methods.


def trunk_probe(double_blocks: nn.ModuleList, x: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """The first double-stream block's timestep-modulated ``x`` input ``[B, L, w]``, float32 (its
    ``modulated_input``); nothing else of the trunk runs (no attention)."""
    if len(double_blocks) == 0:
        raise ValueError("the trunk has no double-stream block to probe")
    modulated_input = getattr(double_blocks[0], "modulated_input", None)
    if modulated_input is None:
        raise ValueError(f"{type(double_blocks[0]).__name__} has no modulated_input to probe")
    return modulated_input(x, vec).float()


def trunk_head(
    double_blocks: nn.ModuleList, x: torch.Tensor, ctx: torch.Tensor, vec: torch.Tensor, rope: Rope
) -> dict[str, torch.Tensor]:
    """The first double-stream block on the embedded inputs ``x [B, Lx, w]``, ``ctx [B, Lc, w]``,
    ``vec [B, cond_dim]``: the trunk state (see above; with no double block the inputs as they are,
    residual zero)."""
    x1, ctx1 = double_blocks[0](x, ctx, vec, rope) if len(double_blocks) else (x, ctx)
    return {"x": x1, "ctx": ctx1, "vec": vec, "residual": x1.float() - x.float()}


def state_tensor(state: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    """``state[key]``, or a ValueError naming the key the state lacks."""
    if key not in state:
        raise ValueError(f"state: no {key!r} (pass the state the head call returned; it has {sorted(state)})")
    return state[key]


def trunk_rest(
    double_blocks: nn.ModuleList,
    single_blocks: Iterable[nn.Module],
    final: nn.Module,
    state: dict[str, torch.Tensor],
    rope: Rope,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The blocks after the first and the final layer on a :func:`trunk_head` state: ``(output,
    rest)``, ``rest`` (float32) being the ``x`` tokens read by the final layer minus ``state["x"]``."""
    x0, ctx, vec = (state_tensor(state, k) for k in ("x", "ctx", "vec"))
    x = x0
    for blk in list(double_blocks)[1:]:
        x, ctx = blk(x, ctx, vec, rope)
    lc = ctx.shape[1]
    h = torch.cat((ctx, x), dim=1)
    for blk in single_blocks:
        h = blk(h, vec, rope)
    hx = h[:, lc:]
    return final(hx, vec), hx.float() - x0.float()


def trunk_finish(final: nn.Module, state: dict[str, torch.Tensor], rest: torch.Tensor) -> torch.Tensor:
    """The final layer on ``state["x"] + rest`` (``rest``: a residual of the blocks after the first,
    as :func:`trunk_rest` returns it): the output without running those blocks."""
    x, vec = state_tensor(state, "x"), state_tensor(state, "vec")
    if tuple(rest.shape) != tuple(x.shape):
        raise ValueError(f"rest must be {list(x.shape)} (the shape of state['x']), got {list(rest.shape)}")
    return final((x.float() + rest.to(x.device, torch.float32)).to(x.dtype), vec)


def mmdit_trunk(
    double_blocks: nn.ModuleList,
    single_blocks: Iterable[nn.Module],
    final: nn.Module,
    x: torch.Tensor,
    ctx: torch.Tensor,
    vec: torch.Tensor,
    rope: Rope,
) -> torch.Tensor:
    """The whole trunk: :func:`trunk_rest` of :func:`trunk_head`."""
    return trunk_rest(double_blocks, single_blocks, final, trunk_head(double_blocks, x, ctx, vec, rope), rope)[0]


class TrunkNetwork(nn.Module):
    """A network built around the trunk (VisDiT and TrajDiT, ours and Epona's): the trunk's pieces
    as methods over its ``double_blocks``, ``single_blocks``, :meth:`final_layer_module` and
    :meth:`rope`. A subclass embeds its inputs, calls :meth:`_trunk_head` (its ``head``) and may
    post-process the final layer's output in :meth:`_output` (reading what its head put into the
    state); its forward is ``rest(head(...))["out"]``."""

    double_blocks: nn.ModuleList
    single_blocks: nn.ModuleList

    def final_layer_module(self) -> nn.Module:
        raise NotImplementedError

    def rope(self, device: torch.device) -> Rope:
        raise NotImplementedError

    def _output(self, out: torch.Tensor, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """The final layer's output -> the network's output (default: as it is)."""
        return out

    def _trunk_probe(self, x: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        return trunk_probe(self.double_blocks, x, vec)

    def _trunk_head(self, x: torch.Tensor, ctx: torch.Tensor, vec: torch.Tensor) -> dict[str, torch.Tensor]:
        return trunk_head(self.double_blocks, x, ctx, vec, self.rope(x.device))

    def rest(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The blocks after the first, the final layer and the output on a head state: ``out``
        (what the network's forward returns) and ``rest`` (float32: the residual of those blocks on
        the ``x`` tokens)."""
        rope = self.rope(state_tensor(state, "x").device)
        out, rest = trunk_rest(self.double_blocks, self.single_blocks, self.final_layer_module(), state, rope)
        return {"out": self._output(out, state), "rest": rest}

    def finish(self, state: dict[str, torch.Tensor], rest: torch.Tensor) -> torch.Tensor:
        """The network's output from a head state and a (cached) ``rest`` residual: the final layer
        only."""
        return self._output(trunk_finish(self.final_layer_module(), state, rest), state)
