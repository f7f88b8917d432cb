"""Epona as a :class:`~disk.models.base.WorldModel`: its MST, TrajDiT, VisDiT and DC-AE behind the
engine's three network calls.

How Epona's conventions map to ours (our engine, sampler, controller and trace are unchanged):

- **Poses.** Epona's ``rel_pose`` / ``rel_yaw`` of context frame ``i`` are the ego motion from
  frame ``i - 1`` to frame ``i`` in frame ``i - 1``'s coordinates (x forward, y lateral in metres,
  yaw in degrees; the first frame's is zero): exactly the ``poses [b, T, 3]`` our engine keeps. The
  MST tokenizes them (:func:`~disk.models.epona.tokens.poses_to_indices`); its ``evaluate`` takes
  one more pose than frames (the next frame's, used only for the pose embedding it returns), which
  we pad with zeros: our engine conditions VisDiT on the *predicted* first pose, as Epona's
  ``step_eval`` does with ``self_pred_traj=True``.
- **Trajectory.** TrajDiT predicts ``traj_len`` future poses relative to the current frame in
  Epona's normalised space (``x -> 2x / pose_x_bound - 1``, ``y -> y / pose_y_bound``,
  ``yaw -> yaw / yaw_bound``); :meth:`EponaWorldModel.denormalize_trajectory` inverts it with the
  checkpoint's bounds. The first denormalised pose is the motion into the generated frame, which
  the engine appends to the pose window (Epona's chain of forward).
- **Time.** Rectified flow with ``t = 0`` noise and ``t = 1`` data; the networks get ``t`` as it is
  on the grid (Epona's ``get_schedule``, value for value: :func:`~disk.models.epona.schedule.epona_schedule`)
  and return ``data - noise``; Euler ``x <- x + (t_{i+1} - t_i) v``. DISK's diffs and the trace are
  computed by our controller on these states, as for every model.
- **Frames.** Latents are ``[tokens, channels]`` per frame (``16 x 32 = 512`` tokens of 32 channels
  for 512 x 1024 frames); the DC-AE maps frames in [0, 1] to them and back.

Weights live in float32 or bfloat16 (``dtype``); on CUDA, and with bf16 weights on the CPU, every call
runs under bf16 autocast; float32 weights on the CPU run in float32. Outputs are float32.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, cast

import torch
from torch import nn

from ..base import Cond, FrameCodec, State, TorchNetworks, WorldModel
from .config import EponaConfig
from .dit import EponaFluxDiT, EponaTrajDiT
from .schedule import epona_schedule
from .stt import EponaSTT
from .tokens import denormalize_traj, normalize_traj, poses_to_indices, yaws_to_indices

if TYPE_CHECKING:
    from .dcae import EponaDCAECodec

# our checkpoint's key prefixes, one per network (Epona's attribute names)
PREFIXES = ("model", "dit", "traj_dit")
VAE_PREFIX = "vae"


class NoCodec(FrameCodec):
    """The DC-AE slot of a checkpoint converted without ``--vae``: the latent geometry is known,
    frames cannot be encoded or decoded."""

    def __init__(self, cfg: EponaConfig):
        h, w = cfg.image_size  # two ints: EponaConfig checks it
        self.image_size = (h, w)
        self.grid = cfg.latent_hw
        self.channels = cfg.vae_emb_dim

    def _missing(self) -> ValueError:
        return ValueError(
            "this Epona checkpoint holds no DC-AE: convert it with `disk convert-epona ... --vae DCAE` "
            "to encode and decode frames"
        )

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        raise self._missing()

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        raise self._missing()


def _dcae_codec(cfg: EponaConfig) -> FrameCodec:
    from .dcae import EponaDCAE, EponaDCAECodec

    if cfg.vae_embed_dim != 32 or cfg.downsample_size != 32:
        raise ValueError(
            f"the Epona DC-AE is the f32c32: vae_embed_dim and downsample_size must be 32, "
            f"got {cfg.vae_embed_dim} and {cfg.downsample_size}"
        )
    dcae = EponaDCAE(
        widths=cfg.dcae_widths,
        encoder_depths=cfg.dcae_encoder_depths,
        decoder_depths=cfg.dcae_decoder_depths,
        latent_channels=cfg.vae_embed_dim,
        encoder_temporal=cfg.add_encoder_temporal,
        decoder_temporal=cfg.add_decoder_temporal,
        temporal_frames=cfg.temporal_patch_size,
    )
    return EponaDCAECodec(dcae, tuple(cfg.image_size), cfg.patch_size)


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device) -> torch.dtype:
    """``None`` / ``"auto"``: bfloat16 on CUDA, float32 elsewhere."""
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype in (None, "auto"):
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    names = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}
    if dtype not in names:
        raise ValueError(f"dtype must be one of auto, float32, bfloat16, got {dtype!r}")
    return names[dtype]


class EponaWorldModel(TorchNetworks, WorldModel):
    """Epona's networks of ``config`` on ``device``.

    ``with_vae``: build the DC-AE too (else :class:`NoCodec`). The networks are built with
    PyTorch's default initialisation (random weights); a converted checkpoint is loaded into them
    by :func:`disk.models.epona.checkpoint.load_epona_checkpoint`. ``device="meta"`` builds shapes
    only (parameter counts, key lists)."""

    def __init__(
        self,
        config: EponaConfig | None = None,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype | None = None,
        with_vae: bool = True,
        compile: bool = False,
    ):
        cfg = config or EponaConfig()
        self.config = cfg
        self.name = "epona"
        self.device = torch.device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.context_frames = cfg.condition_frames
        self.traj_len = cfg.traj_len
        with torch.device(self.device):
            self.stt = EponaSTT(cfg)
            self.dit = EponaFluxDiT(cfg)
            self.traj_dit = EponaTrajDiT(cfg)
            self.codec: FrameCodec = _dcae_codec(cfg) if with_vae else NoCodec(cfg)
        for net in self.networks().values():
            net.to(dtype=self.dtype).eval().requires_grad_(False)
        self._dit_forward = self.dit.velocity
        self._traj_forward = self.traj_dit.velocity
        if compile:
            self._dit_forward = torch.compile(self.dit.velocity, dynamic=True)
            self._traj_forward = torch.compile(self.traj_dit.velocity, dynamic=True)

    # -- plumbing ---------------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """The networks by checkpoint prefix (``model`` = MST, ``dit`` = VisDiT, ``traj_dit``, and
        ``vae`` = the DC-AE when there is one)."""
        nets: dict[str, nn.Module] = {"model": self.stt, "dit": self.dit, "traj_dit": self.traj_dit}
        if self.has_vae:
            nets[VAE_PREFIX] = cast("EponaDCAECodec", self.codec).dcae  # has_vae: not the NoCodec
        return nets

    @property
    def has_vae(self) -> bool:
        return not isinstance(self.codec, NoCodec)

    def _ctx(self):
        # bf16 weights run under bf16 autocast (on the CPU too): the MST keeps its residual stream
        # in float32, as Epona's does under autocast
        if self.device.type == "cuda" or (self.dtype == torch.bfloat16 and self.device.type == "cpu"):
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _in(self, x: torch.Tensor) -> torch.Tensor:
        # float32 in: each network casts to its weights' dtype itself (the time stays float32 into
        # its sinusoidal embedding, as in Epona)
        return torch.as_tensor(x).to(self.device, torch.float32)

    def time_grid(self, steps: int, tokens: int) -> torch.Tensor:
        """Epona's own grid (float32 arithmetic, as its ``get_schedule``), as float64 values."""
        return epona_schedule(steps, tokens).double()

    def cond_shapes(self) -> dict[str, tuple]:
        """The per-sample shape of the conditioning: the MST tokens of the last frame."""
        return {"ctx": (self.config.total_token_size, self.config.n_embd)}

    # -- Epona's pose conventions -----------------------------------------------------------------
    def normalize_trajectory(self, poses: torch.Tensor) -> torch.Tensor:
        return normalize_traj(poses, self.config)

    def denormalize_trajectory(self, poses: torch.Tensor) -> torch.Tensor:
        return denormalize_traj(poses, self.config)

    def pose_indices(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Physical poses ``[b, n, 3]`` -> the MST's pose indices ``[b, n, 2]`` and yaw indices ``[b, n, 1]``."""
        cfg = self.config
        poses = poses.to(self.device, torch.float32)
        return (
            poses_to_indices(poses[..., 0:2], cfg.pose_x_vocab_size, cfg.pose_y_vocab_size),
            yaws_to_indices(poses[..., 2:3], cfg.yaw_vocab_size),
        )

    # -- WorldModel -------------------------------------------------------------------------------
    def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        b = latents.shape[0]
        # Epona's evaluate reads one pose more than frames (the target's), used only for the pose
        # embedding it returns, which we do not use (VisDiT takes the predicted pose's)
        padded = torch.cat((poses.to(self.device, torch.float32), torch.zeros(b, 1, 3, device=self.device)), dim=1)
        pose_idx, yaw_idx = self.pose_indices(padded)
        with torch.inference_mode(), self._ctx():
            feats, _ = self.stt.evaluate(self._in(latents), pose_idx, yaw_idx, sample_last=True)
        return {"ctx": feats.float()}

    def pose_embedding(self, pose: torch.Tensor) -> torch.Tensor:
        """The MST's embedding ``[b, 3 * n_embd]`` of the first predicted pose ``[b, 3]`` (normalised)."""
        physical = self.denormalize_trajectory(pose.to(self.device, torch.float32))
        pose_idx, yaw_idx = self.pose_indices(physical.unsqueeze(1))
        with torch.inference_mode(), self._ctx():
            return self.stt.get_pose_emb(pose_idx, yaw_idx)

    def _inputs(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None) -> tuple:
        """The branch network's inputs of one evaluation (the vision's with the pose embedding)."""
        ins = (self._in(x), self._in(t), self._in(cond["ctx"]))
        if branch == "trajectory":
            return ins
        return (*ins, self._in(self.pose_embedding(cast(torch.Tensor, pose))))

    def _net(self, branch: str) -> EponaTrajDiT | EponaFluxDiT:
        return self.traj_dit if branch == "trajectory" else self.dit

    def trajectory_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        args = self._inputs("trajectory", x, t, cond, None)
        with torch.inference_mode(), self._ctx():
            v = self._traj_forward(*args)
        return v.float()

    def vision_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        args = self._inputs("vision", x, t, cond, pose)
        with torch.inference_mode(), self._ctx():
            v = self._dit_forward(*args)
        return v.float()

    # -- partial calls (WorldModel.probe / head / rest / finish; never compiled) -------------------
    @property
    def supports_probes(self) -> bool:
        return True

    def _probe(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None):
        args = self._inputs(branch, x, t, cond, pose)
        with torch.inference_mode(), self._ctx():
            return self._net(branch).probe(*args).float()

    def _head(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None) -> State:
        """The trunk state: ``x``, ``ctx``, ``vec``, ``residual`` (Epona's output needs nothing more)."""
        args = self._inputs(branch, x, t, cond, pose)
        with torch.inference_mode(), self._ctx():
            return self._net(branch).head(*args)

    def _rest(self, branch: str, state: State) -> State:
        with torch.inference_mode(), self._ctx():
            r = self._net(branch).rest(state)
        return {"velocity": r["out"].float(), "rest": r["rest"]}

    def _finish(self, branch: str, state: State, rest: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), self._ctx():
            return self._net(branch).finish(state, self._in(rest)).float()


def build_epona_model(
    config: EponaConfig | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    dtype: str | torch.dtype | None = None,
    with_vae: bool = True,
    compile: bool = False,
) -> EponaWorldModel:
    """An :class:`EponaWorldModel` with random weights drawn deterministically from ``seed`` (on the
    device itself, in a forked RNG: the caller's RNG state is left as it was)."""
    device = torch.device(device)
    if device.type == "meta":
        return EponaWorldModel(config, device, dtype, with_vae, compile)
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        return EponaWorldModel(config, device, dtype, with_vae, compile)
