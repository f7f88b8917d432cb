"""The analytic backend: a world model whose velocity field has a closed-form solution.

For data distributed as a diagonal Gaussian N(mu, diag(s^2)) and noise N(0, I), with Epona's
path ``x_t = t * data + (1 - t) * noise``, the exact rectified-flow velocity is

    v(x, t) = E[data - noise | x_t = x] = mu + (t s^2 - (1 - t)) / (t^2 s^2 + (1 - t)^2) * (x - t mu)

and the exact ODE solution from noise z at t = 0 is ``x_1 = mu + s * z``. The "MST" of this
backend maps the context to (mu, s) of both branches deterministically:

- trajectory: constant-motion extrapolation of the last ego motion (k times the last delta pose
  for the k-th future pose, normalised), s = 0.01 in normalised units (0.25 m in x);
- vision: the last context latent (a persistence forecast) plus a fixed linear function of the
  conditioning pose, with per-element scales s in [0.05, 0.5] (a fixed pattern, so that the
  diffusion steps differ in difficulty).

It is a real backend with a known answer: tests measure the sampler's and the controller's error
against :func:`AnalyticWorldModel.exact_trajectory` / :func:`AnalyticWorldModel.exact_vision`, and
CI runs whole rollouts through it in milliseconds.
"""

from __future__ import annotations

import torch

from .base import Cond, FrameCodec, WorldModel
from .codec import PatchCodec
from .poses import normalize_poses

POSE_GAIN = 0.1
TRAJ_SCALE = 0.01


def gaussian_velocity(x: torch.Tensor, t: torch.Tensor, mu: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """The exact rectified-flow velocity of N(mu, diag(s^2)); ``t`` [b] broadcast over the rest."""
    t = t.to(x.dtype).reshape(-1, *([1] * (x.dim() - 1)))
    s2 = s * s
    coef = (t * s2 - (1 - t)) / (t * t * s2 + (1 - t) ** 2)
    return mu + coef * (x - t * mu)


class AnalyticWorldModel(WorldModel):
    """Closed-form world model with the same shapes as the ``tiny`` neural model."""

    def __init__(
        self,
        image_size: tuple[int, int] = (64, 128),
        patch: int = 8,
        context_frames: int = 10,
        traj_len: int = 15,
        device: torch.device | str = "cpu",
        codec: FrameCodec | None = None,
    ) -> None:
        self.name = "analytic"
        self.device = torch.device(device)
        self.codec = codec if codec is not None else PatchCodec(image_size, patch)
        self.context_frames = context_frames
        self.traj_len = traj_len
        tokens, channels = self.vision_shape
        n = torch.arange(tokens * channels, dtype=torch.float32)
        self._s_vis = (0.05 + 0.45 * (0.5 + 0.5 * torch.sin(0.37 * n))).reshape(tokens, channels).to(self.device)
        c = torch.arange(channels, dtype=torch.float32)
        self._pose_proj = torch.stack((torch.cos(0.3 * c), torch.sin(0.7 * c), torch.cos(1.1 * c + 0.5))).to(
            self.device
        )  # [3, C]
        self._k = torch.arange(1, traj_len + 1, dtype=torch.float32, device=self.device)

    def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        b = latents.shape[0]
        last_motion = poses[:, -1].to(self.device, torch.float32)  # [b, 3]
        future = self._k.reshape(1, -1, 1) * last_motion.reshape(b, 1, 3)
        mu_traj = normalize_poses(future)
        return {
            "mu_traj": mu_traj,
            "s_traj": torch.full_like(mu_traj, TRAJ_SCALE),
            "mu_vis": latents[:, -1].to(self.device, torch.float32).contiguous(),
            "s_vis": self._s_vis.expand(b, -1, -1),
        }

    def vision_mean(self, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        shift = POSE_GAIN * (pose.to(torch.float32) @ self._pose_proj)  # [b, C]
        return cond["mu_vis"] + shift.unsqueeze(1)

    def trajectory_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        return gaussian_velocity(x, t, cond["mu_traj"], cond["s_traj"])

    def vision_velocity(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        return gaussian_velocity(x, t, self.vision_mean(cond, pose), cond["s_vis"])

    # -- the known answers --------------------------------------------------------------------
    def exact_trajectory(self, noise: torch.Tensor, cond: Cond) -> torch.Tensor:
        return cond["mu_traj"] + cond["s_traj"] * noise

    def exact_vision(self, noise: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        return self.vision_mean(cond, pose) + cond["s_vis"] * noise
