"""The neural Epona-style world model: frame codec + MST + TrajDiT + VisDiT.

:class:`NeuralWorldModel` fills :class:`disk.models.base.WorldModel` with the networks of a
:class:`~disk.models.config.ModelConfig`. Every call runs under ``torch.inference_mode()``, in bf16
autocast on CUDA and in plain float32 elsewhere; outputs are float32.

:func:`build_neural_model` builds one with a deterministic random initialisation (PyTorch's default
fan-in uniform init everywhere, nothing zero-initialised, so an untrained model gives a non-trivial
velocity that depends on ``x``, ``t`` and the pose). On ``torch.device("meta")`` it builds the
shapes only (parameter counts of the full ``epona`` sizes without allocating them).
"""

from __future__ import annotations

import contextlib
from typing import cast

import torch
from torch import nn

from .base import Cond, FrameCodec, State, TorchNetworks, WorldModel
from .codec import ConvCodec, PatchCodec
from .config import ModelConfig, get_config
from .layers import state_tensor
from .mst import MST
from .poses import constant_velocity_poses, motion_features, normalize_poses
from .trajdit import TrajDiT
from .visdit import VisDiT, check_t


def make_codec(cfg: ModelConfig, device: str | torch.device | None = None) -> FrameCodec:
    """The frame codec of a configuration (a ``conv`` codec's weights built on ``device``)."""
    if cfg.codec == "patch":
        return PatchCodec(cfg.image_size, cfg.patch_size)
    return ConvCodec(cfg.image_size, cfg.patch_size, cfg.latent_channels, cfg.codec_widths, device)


MIN_ONE_MINUS_T = 1e-3


def data_to_velocity(data: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The rectified-flow velocity ``(data - x_t) / (1 - t)`` of a data prediction (``t`` [b]); on
    Euler's grid the last step then lands exactly on the predicted data."""
    one_minus_t = (1.0 - t.float()).clamp_min(MIN_ONE_MINUS_T).reshape(-1, *([1] * (x.dim() - 1)))
    return (data - x.float()) / one_minus_t


class NeuralWorldModel(TorchNetworks, WorldModel):
    """Codec + MST + TrajDiT + VisDiT of ``config``; the networks are built on ``device``
    (PyTorch's default init drawn from the global RNG: use :func:`build_neural_model` for a
    seeded model)."""

    def __init__(self, config: str | ModelConfig, device: str | torch.device = "cpu"):
        cfg = get_config(config)
        self.config = cfg
        self.name = f"neural-{cfg.name}"
        self.context_frames = cfg.context_frames
        self.traj_len = cfg.traj_len
        self.device = torch.device(device)
        self.codec = make_codec(cfg, self.device)
        with torch.device(self.device):
            self.mst = MST(cfg)
            self.traj = TrajDiT(cfg)
            self.vis = VisDiT(cfg)
        for net in self.networks().values():
            net.eval()
            net.requires_grad_(False)

    # -- plumbing ---------------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """The networks by checkpoint prefix: MST, TrajDiT, VisDiT and, for a learnt codec, the
        codec (``codec``)."""
        nets: dict[str, nn.Module] = {"mst": self.mst, "traj": self.traj, "vis": self.vis}
        if isinstance(self.codec, ConvCodec):
            nets["codec"] = self.codec.net
        return nets

    def to(self, device: str | torch.device) -> NeuralWorldModel:
        self.device = torch.device(device)
        for net in self.networks().values():
            net.to(self.device)
        return self

    def _ctx(self):
        if self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _in(self, x: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(x).to(self.device, torch.float32)

    # -- WorldModel -------------------------------------------------------------------------------
    def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        """``ctx``: the MST tokens; with ``vis_residual`` also ``last`` (the last context latent),
        with ``traj_target = "cv_residual"`` also ``prior`` (the constant-velocity poses of the
        last context motion, normalised), with ``traj_motion`` also ``motion`` (the latest
        motions' features, :func:`~disk.models.poses.motion_features`)."""
        with torch.inference_mode(), self._ctx():
            latents, poses = self._in(latents), self._in(poses)
            cond = {"ctx": self.mst(latents, poses).float()}
        cond.update(extra_cond(self.config, latents, poses))
        return cond

    def _net(self, branch: str) -> TrajDiT | VisDiT:
        return self.traj if branch == "trajectory" else self.vis

    def _inputs(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None) -> tuple:
        """The branch network's inputs (on the device, float32) of one evaluation."""
        ins = (self._in(x), self._in(t), self._in(cond["ctx"]))
        if branch == "trajectory":
            extra = [self._in(cond[k]) if k in cond else None for k in ("prior", "motion")]
            return (*ins, *extra)
        last = self._in(cond["last"]) if "last" in cond else None
        return (*ins, self._in(cast(torch.Tensor, pose)), last)

    def _data_target(self, branch: str) -> bool:
        """Whether the branch network predicts the data (turned into the velocity here)."""
        if branch == "trajectory":
            return self.config.traj_target == "cv_residual"
        return self.config.vis_target == "data"

    def _velocity(self, branch: str, out: torch.Tensor, state: State) -> torch.Tensor:
        """The network's output (float32) -> the velocity; a data target reads the noisy input
        ``x_t`` and the time ``t`` from ``state``."""
        if not self._data_target(branch):
            return out
        return data_to_velocity(out, state_tensor(state, "x_t"), state_tensor(state, "t"))

    def _branch_velocity(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None):
        with torch.inference_mode(), self._ctx():
            out = self._net(branch)(*self._inputs(branch, x, t, cond, pose)).float()
        return self._velocity(branch, out, {"x_t": self._in(x), "t": self._in(t)})

    def trajectory_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        return self._branch_velocity("trajectory", x, t, cond, None)

    def vision_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        return self._branch_velocity("vision", x, t, cond, pose)

    # -- partial calls (WorldModel.probe / head / rest / finish) ----------------------------------
    @property
    def supports_probes(self) -> bool:
        return True

    def _probe(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None):
        with torch.inference_mode(), self._ctx():
            return self._net(branch).probe(*self._inputs(branch, x, t, cond, pose)).float()

    def _head(self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None) -> State:
        """The trunk state (``x``, ``ctx``, ``vec``, ``residual``), the network's ``prior`` /
        ``last`` (residual targets) and, for a data target, ``x_t`` and ``t`` ``[b]``."""
        with torch.inference_mode(), self._ctx():
            state = self._net(branch).head(*self._inputs(branch, x, t, cond, pose))
        if self._data_target(branch):
            xt = self._in(x)
            state.update(x_t=xt, t=check_t(self._in(t), xt.shape[0]))
        return state

    def _rest(self, branch: str, state: State) -> State:
        with torch.inference_mode(), self._ctx():
            r = self._net(branch).rest(state)
            out = r["out"].float()
        return {"velocity": self._velocity(branch, out, state), "rest": r["rest"]}

    def _finish(self, branch: str, state: State, rest: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), self._ctx():
            out = self._net(branch).finish(state, self._in(rest)).float()
        return self._velocity(branch, out, state)


def extra_cond(cfg: ModelConfig, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
    """The conditioning besides the MST tokens (see :meth:`NeuralWorldModel.condition`), from the
    context ``latents [b, T, tokens, C]`` and delta ``poses [b, T, 3]``."""
    out: Cond = {}
    if cfg.vis_residual:
        out["last"] = latents[:, -1].float()
    out.update(motion_cond(cfg, poses))
    return out


def motion_cond(cfg: ModelConfig, poses: torch.Tensor) -> Cond:
    """The conditioning TrajDiT reads from the context's delta ``poses [b, T, 3]`` besides the
    MST tokens: ``prior`` with ``cv_residual``, ``motion`` with ``traj_motion``."""
    out: Cond = {}
    if cfg.traj_target == "cv_residual":
        out["prior"] = normalize_poses(constant_velocity_poses(poses[:, -1], cfg.traj_len)).float()
    if cfg.traj_motion:
        out["motion"] = motion_features(poses[:, -cfg.traj_motion :])
    return out


def build_neural_model(
    config: str | ModelConfig, device: str | torch.device = "cpu", seed: int = 0
) -> NeuralWorldModel:
    """A :class:`NeuralWorldModel` with weights drawn deterministically from ``seed``.

    The weights are drawn on the CPU inside a forked RNG (the caller's global RNG state is left
    as it was) and then moved to ``device``, so a seed gives the same weights on every device.
    ``device="meta"`` builds the shapes only.
    """
    device = torch.device(device)
    if device.type == "meta":
        return NeuralWorldModel(config, device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = NeuralWorldModel(config, "cpu")
    return model.to(device)
