"""Epona's two diffusion networks, written by us: VisDiT (Epona's ``FluxDiT``) and TrajDiT.

Both are Flux-style MM-DiTs with Epona's parameter names, so that the ``module.dit.*`` and
``module.traj_dit.*`` tensors of a released Epona checkpoint load into :class:`EponaFluxDiT` and
:class:`EponaTrajDiT` with ``strict=True`` (the prefix stripped). They are built from an
:class:`~disk.models.epona.config.EponaConfig` as Epona's ``TrainTransformersDiT`` builds them:

========================  =================================  =================================
Epona parameter           VisDiT (``FluxDiT``)               TrajDiT
========================  =================================  =================================
in / out channels         ``vae_emb_dim`` (32)               ``traj_token_size`` (3)
context (cond) width      ``n_embd`` (2048)                  ``n_embd``
pose vector ``y`` width   ``n_embd * 3 * block_size`` (6144) none
hidden size / heads       ``n_embd_dit`` / ``n_head_dit``    ``n_embd_dit_traj`` / ``n_head_dit_traj``
double / single blocks    ``n_layer[1]`` / ``n_layer[2]``    ``n_layer_traj[0]`` / ``n_layer_traj[1]``
RoPE axes                 ``axes_dim_dit``                   ``axes_dim_dit_traj``
fixed                     MLP ratio 4, RoPE theta 10000, qkv bias, no guidance embedding
========================  =================================  =================================

One evaluation (``velocity``; ``forward`` is the same call):

- the noisy input ``x`` (``Linear`` to the hidden size) and the context ``cond`` (the MST tokens of
  the frame being predicted, ``[b, total_token_size, n_embd]``, ``Linear`` to the hidden size) run
  as two streams through the double-stream blocks with one joint attention over ``cat(cond, x)``,
  then as one sequence through the single-stream blocks; a final adaLN layer maps the ``x`` tokens
  back to ``out_channels``;
- the adaLN vector is ``MLP(timestep embedding of t)``, plus for VisDiT ``MLP(y)``, ``y`` being the
  pose embedding of the next frame's pose (the MST's ``get_pose_emb``);
- RoPE from 3-axis position ids (Epona's ``prepare_ids``): image token ``(0, row, col)``, trajectory
  token ``(0, 0, index)``, context token ``(0, 0, 0)`` (so the context is not rotated); each axis
  ``a`` turns ``axes_dim[a] / 2`` consecutive pairs of every head. The ids are the same for every
  sample, so the rotation table is built once per device and broadcast over the batch.

Partial calls (the caching step policies, :class:`~disk.models.layers.TrunkNetwork`): ``probe``
(the first double block's modulated ``x`` tokens), ``head`` (the inputs and the first double
block), ``rest`` and ``finish``; ``velocity`` is ``rest(head(...))``.

Time and velocity (Epona's rectified flow, which is also ours): ``x_t = t * data + (1 - t) * noise``,
``t = 0`` noise, ``t = 1`` data, and the networks predict ``data - noise``. Epona's ``sample`` loop
over its grid ``t_0 = 0 .. t_K = 1`` (:func:`~disk.models.epona.schedule.epona_schedule`) passes
``t_i`` itself, unscaled, as a float32 ``[b]`` tensor (the timestep embedding multiplies by 1000
inside), then steps ``x <- x + (t_{i+1} - t_i) * v``; ``velocity(x, t_i, ...)`` is that one network
call, and :func:`disk.orchestration.sampler.euler_sample` over Epona's grid is Epona's ``sample``.
Under Epona's bf16 autocast the MST features are float32 (its residual stream is), so ``t`` and the
Euler state stay float32 there too; the velocity comes out in bf16.

Dtypes: float32 on CPU; on CUDA bf16 autocast over float32 weights (as Epona runs), or weights cast
to bf16 (inputs are cast to the weights' dtype). Attention is ``F.scaled_dot_product_attention``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ..layers import (
    MLP,
    MLPEmbedder,
    Modulation,
    RMSNorm,
    Rope,
    TrunkNetwork,
    attention,
    modulate,
    sinusoidal_embedding,
    split_heads,
)
from ..visdit import check_t
from .config import EponaConfig

MLP_RATIO = 4.0
ROPE_THETA = 10_000
TIME_FREQ_DIM = 256  # sinusoidal features of t (scaled by 1000) fed to ``time_in``


# -- position ids and their rotary table -----------------------------------------------------------
def image_ids(h: int, w: int) -> torch.Tensor:
    """``[h * w, 3]`` float32: ``(0, row, col)`` of each image token, row-major (Epona's ``img_ids``)."""
    rows = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    cols = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w)
    return torch.stack((torch.zeros(h, w), rows, cols), dim=-1).reshape(h * w, 3)


def trajectory_ids(n: int) -> torch.Tensor:
    """``[n, 3]`` float32: ``(0, 0, i)`` of trajectory token ``i`` (Epona's ``traj_ids``)."""
    ids = torch.zeros(n, 3)
    ids[:, 2] = torch.arange(n, dtype=torch.float32)
    return ids


def context_ids(n: int) -> torch.Tensor:
    """``[n, 3]`` zeros: the context tokens carry no position (Epona's ``cond_ids``)."""
    return torch.zeros(n, 3)


def rope_table(
    ids: torch.Tensor, axes_dim: Sequence[int], theta: float = ROPE_THETA
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)``, each ``[L, sum(axes_dim) // 2]`` float32, of position ids ``[L, len(axes_dim)]``.

    Axis ``a`` owns ``axes_dim[a] // 2`` consecutive rotated pairs with frequencies
    ``1 / theta ** (2j / axes_dim[a])``; angles and their cos / sin are taken in float64, as Epona
    takes them, then rounded to float32.
    """
    if ids.dim() != 2 or ids.shape[1] != len(axes_dim):
        raise ValueError(f"ids must be [L, {len(axes_dim)}], got {tuple(ids.shape)}")
    angles = []
    for a, d in enumerate(axes_dim):
        if d % 2:
            raise ValueError(f"axes_dim[{a}] = {d} must be even")
        omega = 1.0 / (theta ** (torch.arange(0, d, 2, dtype=torch.float64) / d))
        angles.append(ids[:, a].to(torch.float64)[:, None] * omega)
    ang = torch.cat(angles, dim=-1)
    return torch.cos(ang).float(), torch.sin(ang).float()


# -- blocks, with Epona's parameter names ----------------------------------------------------------
def _layer_norm(width: int) -> nn.LayerNorm:
    return nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)


class _QKNorm(nn.Module):
    """Per-head RMSNorm of queries and keys (``query_norm`` / ``key_norm``), returned in v's dtype."""

    def __init__(self, head_dim: int):
        super().__init__()
        self.query_norm = RMSNorm(head_dim)
        self.key_norm = RMSNorm(head_dim)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor):
        return self.query_norm(q).to(v.dtype), self.key_norm(k).to(v.dtype)


class _StreamAttention(nn.Module):
    """One stream's attention weights in a double-stream block: ``qkv``, ``norm``, ``proj``."""

    def __init__(self, width: int, heads: int, qkv_bias: bool):
        super().__init__()
        self.qkv = nn.Linear(width, 3 * width, bias=qkv_bias)
        self.norm = _QKNorm(width // heads)
        self.proj = nn.Linear(width, width)


class _DoubleStreamBlock(nn.Module):
    """Epona's ``DoubleStreamBlock``: the ``img`` (here: the noisy input, image or trajectory) and
    ``cond`` streams, each with its modulation (6 chunks: shift/scale/gate before attention, then
    before the MLP), attention weights and MLP; one joint attention over ``cat(cond, img)``."""

    # registered by name in __init__ (Epona's parameter names); declared here for the type checker
    img_mod: Modulation
    cond_mod: Modulation

    def __init__(self, width: int, heads: int, mlp_ratio: float, qkv_bias: bool):
        super().__init__()
        if width % heads:
            raise ValueError(f"hidden size {width} is not divisible by {heads} heads")
        self.heads = heads
        for stream in ("img", "cond"):
            setattr(self, f"{stream}_mod", Modulation(width, width, 6))
            setattr(self, f"{stream}_norm1", _layer_norm(width))
            setattr(self, f"{stream}_attn", _StreamAttention(width, heads, qkv_bias))
            setattr(self, f"{stream}_norm2", _layer_norm(width))
            setattr(self, f"{stream}_mlp", MLP(width, mlp_ratio))

    def _modulated(self, stream: str, x: torch.Tensor, mod: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return modulate(getattr(self, f"{stream}_norm1")(x), mod[0], mod[1])

    def modulated_input(self, img: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        """The ``img`` stream's timestep-modulated input ``modulate(img_norm1(img), shift, scale)``,
        what its qkv projection reads (no attention computed): TeaCache's indicator."""
        return self._modulated("img", img, self.img_mod(vec))

    def _qkv(self, stream: str, x: torch.Tensor, mod: tuple[torch.Tensor, ...]):
        attn: _StreamAttention = getattr(self, f"{stream}_attn")
        q, k, v = split_heads(attn.qkv(self._modulated(stream, x, mod)), self.heads)
        q, k = attn.norm(q, k, v)
        return q, k, v

    def _finish(self, stream: str, x: torch.Tensor, a: torch.Tensor, mod: tuple[torch.Tensor, ...]):
        x = x + mod[2][:, None] * getattr(self, f"{stream}_attn").proj(a)
        h = modulate(getattr(self, f"{stream}_norm2")(x), mod[3], mod[4])
        return x + mod[5][:, None] * getattr(self, f"{stream}_mlp")(h)

    def forward(
        self, img: torch.Tensor, cond: torch.Tensor, vec: torch.Tensor, rope: Rope
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``img [b, Li, w]``, ``cond [b, Lc, w]``, ``vec [b, w]``; ``rope`` covers ``cat(cond, img)``."""
        im, cm = self.img_mod(vec), self.cond_mod(vec)
        iq, ik, iv = self._qkv("img", img, im)
        cq, ck, cv = self._qkv("cond", cond, cm)
        a = attention(torch.cat((cq, iq), 2), torch.cat((ck, ik), 2), torch.cat((cv, iv), 2), rope)
        lc = cond.shape[1]
        return self._finish("img", img, a[:, lc:], im), self._finish("cond", cond, a[:, :lc], cm)


class _SingleStreamBlock(nn.Module):
    """Epona's ``SingleStreamBlock``: ``linear1`` (qkv and the MLP input, fused), attention and the
    GELU MLP in parallel, ``linear2`` on both; ``modulation`` gives shift/scale/gate."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        if width % heads:
            raise ValueError(f"hidden size {width} is not divisible by {heads} heads")
        self.heads = heads
        self.width = width
        self.mlp_hidden = int(width * mlp_ratio)
        self.linear1 = nn.Linear(width, 3 * width + self.mlp_hidden)
        self.linear2 = nn.Linear(width + self.mlp_hidden, width)
        self.norm = _QKNorm(width // heads)
        self.pre_norm = _layer_norm(width)
        self.mlp_act = nn.GELU(approximate="tanh")
        self.modulation = Modulation(width, width, 3)

    def forward(self, x: torch.Tensor, vec: torch.Tensor, rope: Rope) -> torch.Tensor:
        shift, scale, gate = self.modulation(vec)
        qkv, mlp = self.linear1(modulate(self.pre_norm(x), shift, scale)).split(
            (3 * self.width, self.mlp_hidden), dim=-1
        )
        q, k, v = split_heads(qkv, self.heads)
        q, k = self.norm(q, k, v)
        a = attention(q, k, v, rope)
        return x + gate[:, None] * self.linear2(torch.cat((a, self.mlp_act(mlp)), dim=-1))


class _LastLayer(nn.Module):
    """Epona's ``LastLayer``: LayerNorm, adaLN shift/scale (``adaLN_modulation``), ``linear``."""

    def __init__(self, width: int, out_channels: int):
        super().__init__()
        self.norm_final = _layer_norm(width)
        self.linear = nn.Linear(width, out_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(vec).chunk(2, dim=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


# -- the two networks ------------------------------------------------------------------------------
class _EponaDiT(TrunkNetwork):
    """What VisDiT and TrajDiT share: shape checks, the adaLN time vector, the trunk, the RoPE cache.

    Subclasses register their input layer(s) first, then call :meth:`_build_trunk`, so that the
    parameters come in Epona's order."""

    x_shape: tuple[int, int]
    time_in: MLPEmbedder  # registered by each subclass, before the trunk

    def _build_trunk(
        self,
        cfg: EponaConfig,
        width: int,
        heads: int,
        double: int,
        single: int,
        axes_dim: Sequence[int],
        out_channels: int,
    ) -> None:
        if width % heads or width // heads != sum(axes_dim):
            raise ValueError(f"hidden size {width} / {heads} heads must equal sum(axes_dim) = {sum(axes_dim)}")
        self.cfg = cfg
        self.width, self.heads, self.axes_dim = width, heads, tuple(axes_dim)
        self.cond_shape = (cfg.total_token_size, cfg.n_embd)
        self.cond_in = nn.Linear(cfg.n_embd, width)
        self.double_blocks = nn.ModuleList(
            _DoubleStreamBlock(width, heads, MLP_RATIO, qkv_bias=True) for _ in range(double)
        )
        self.single_blocks = nn.ModuleList(_SingleStreamBlock(width, heads, MLP_RATIO) for _ in range(single))
        self.final_layer = _LastLayer(width, out_channels)
        self._ropes: dict[torch.device, Rope] = {}

    def x_ids(self) -> torch.Tensor:
        raise NotImplementedError

    def position_ids(self) -> torch.Tensor:
        """``[total_token_size + x tokens, 3]``: the ids of ``cat(cond, x)`` (one sample)."""
        return torch.cat((context_ids(self.cfg.total_token_size), self.x_ids()), dim=0)

    def rope(self, device: torch.device) -> Rope:
        """The rotation table of ``cat(cond, x)`` on ``device``, built once (outside inference mode
        and autograd, so that it serves both)."""
        device = torch.device(device)
        if device not in self._ropes:
            with torch.inference_mode(False), torch.no_grad():
                cos, sin = rope_table(self.position_ids(), self.axes_dim, ROPE_THETA)
                self._ropes[device] = (cos.to(device), sin.to(device))
        return self._ropes[device]

    def _check(self, x: torch.Tensor, cond: torch.Tensor) -> int:
        if x.dim() != 3 or tuple(x.shape[1:]) != self.x_shape:
            raise ValueError(f"x must be [b, {self.x_shape[0]}, {self.x_shape[1]}], got {tuple(x.shape)}")
        b = x.shape[0]
        if tuple(cond.shape) != (b, *self.cond_shape):
            raise ValueError(f"cond must be [{b}, {self.cond_shape[0]}, {self.cond_shape[1]}], got {tuple(cond.shape)}")
        return b

    def _time_vec(self, t: torch.Tensor, b: int, device: torch.device, dtype: torch.dtype):
        t = check_t(t, b).to(device)
        return self.time_in(sinusoidal_embedding(t, TIME_FREQ_DIM).to(dtype))

    def final_layer_module(self) -> nn.Module:
        return self.final_layer

    def _head(self, x: torch.Tensor, cond: torch.Tensor, vec: torch.Tensor) -> dict[str, torch.Tensor]:
        """The embedded ``x`` tokens, the context (in the weights' dtype) and the adaLN vector ->
        the trunk state after the first double-stream block (Epona's output needs nothing more)."""
        return self._trunk_head(x, self.cond_in(cond), vec)


class EponaFluxDiT(_EponaDiT):
    """VisDiT: Epona's ``FluxDiT`` (the module docstring has the sizes and conventions).

    ``velocity(x, t, cond, y)``:

    - ``x [b, img_token_size, vae_emb_dim]``: the noisy next-frame latent (tokens row-major over the
      ``latent_hw`` grid), in Epona's latent scale;
    - ``t [b]`` (or a scalar): Epona's time, 0 noise .. 1 data (the grid value of the step);
    - ``cond [b, total_token_size, n_embd]``: the MST tokens of the frame being predicted (Epona's
      ``stt_features`` from ``evaluate(..., sample_last=True)``);
    - ``y [b, 3 * block_size * n_embd]``: the pose embedding of the next frame's pose (Epona's
      ``pose_emb``: ``get_pose_emb`` of the first predicted pose, pose x, pose y, yaw concatenated);

    returns the velocity ``data - noise``, ``[b, img_token_size, vae_emb_dim]``.
    """

    def __init__(self, cfg: EponaConfig):
        super().__init__()
        w = cfg.n_embd_dit
        self.vec_in_dim = cfg.n_embd * (cfg.total_token_size - cfg.img_token_size)
        self.x_shape = (cfg.img_token_size, cfg.vae_emb_dim)
        self.img_in = nn.Linear(cfg.vae_emb_dim, w)
        self.time_in = MLPEmbedder(TIME_FREQ_DIM, w)
        self.vector_in = MLPEmbedder(self.vec_in_dim, w)
        self._build_trunk(cfg, w, cfg.n_head_dit, cfg.n_layer[1], cfg.n_layer[2], cfg.axes_dim_dit, cfg.vae_emb_dim)

    def x_ids(self) -> torch.Tensor:
        return image_ids(*self.cfg.latent_hw)

    def _embed(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Checked inputs -> the image tokens, the context in the weights' dtype, the adaLN vector."""
        b = self._check(x, cond)
        if tuple(y.shape) != (b, self.vec_in_dim):
            raise ValueError(f"y must be [{b}, {self.vec_in_dim}], got {tuple(y.shape)}")
        dtype = self.img_in.weight.dtype
        vec = self._time_vec(t, b, x.device, dtype) + self.vector_in(y.to(dtype))
        return self.img_in(x.to(dtype)), cond.to(dtype), vec

    def probe(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The first double block's modulated image tokens ``[b, img_token_size, n_embd_dit]``, float32."""
        img, _, vec = self._embed(x, t, cond, y)
        return self._trunk_probe(img, vec)

    def head(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """The inputs and the first double-stream block: the trunk state (:meth:`rest` goes on)."""
        return self._head(*self._embed(x, t, cond, y))

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.rest(self.head(x, t, cond, y))["out"]

    forward = velocity


class EponaTrajDiT(_EponaDiT):
    """TrajDiT: Epona's ``TrajDiT`` (the module docstring has the sizes and conventions).

    ``velocity(x, t, cond)``:

    - ``x [b, traj_len, traj_token_size]``: the noisy trajectory, normalised as Epona normalises it
      (``x -> 2x / pose_x_bound - 1``, ``y -> y / pose_y_bound``, ``yaw -> yaw / yaw_bound``);
    - ``t [b]`` (or a scalar): Epona's time, 0 noise .. 1 data;
    - ``cond [b, total_token_size, n_embd]``: the MST tokens, as for VisDiT;

    returns the velocity ``[b, traj_len, traj_token_size]``.
    """

    def __init__(self, cfg: EponaConfig):
        super().__init__()
        w = cfg.n_embd_dit_traj
        self.x_shape = (cfg.traj_len, cfg.traj_token_size)
        self.traj_in = nn.Linear(cfg.traj_token_size, w)
        self.time_in = MLPEmbedder(TIME_FREQ_DIM, w)
        self._build_trunk(
            cfg,
            w,
            cfg.n_head_dit_traj,
            cfg.n_layer_traj[0],
            cfg.n_layer_traj[1],
            cfg.axes_dim_dit_traj,
            cfg.traj_token_size,
        )

    def x_ids(self) -> torch.Tensor:
        return trajectory_ids(self.cfg.traj_len)

    def _embed(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Checked inputs -> the trajectory tokens, the context in the weights' dtype, the adaLN vector."""
        b = self._check(x, cond)
        dtype = self.traj_in.weight.dtype
        return self.traj_in(x.to(dtype)), cond.to(dtype), self._time_vec(t, b, x.device, dtype)

    def probe(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The first double block's modulated trajectory tokens ``[b, traj_len, n_embd_dit_traj]``, float32."""
        tr, _, vec = self._embed(x, t, cond)
        return self._trunk_probe(tr, vec)

    def head(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> dict[str, torch.Tensor]:
        """The inputs and the first double-stream block: the trunk state (:meth:`rest` goes on)."""
        return self._head(*self._embed(x, t, cond))

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.rest(self.head(x, t, cond))["out"]

    forward = velocity
