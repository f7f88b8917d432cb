"""Epona's pose normalisation: x -> 2x/50 - 1, y -> y/10, yaw -> yaw/12 (x, y in m, yaw in degrees)."""

from __future__ import annotations

import torch

X_RANGE = 50.0
Y_SCALE = 10.0
YAW_SCALE = 12.0


def normalize_poses(poses: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` physical poses -> normalised poses."""
    x, y, yaw = poses.unbind(-1)
    return torch.stack((2.0 * x / X_RANGE - 1.0, y / Y_SCALE, yaw / YAW_SCALE), dim=-1)


def denormalize_poses(poses: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize_poses`."""
    x, y, yaw = poses.unbind(-1)
    return torch.stack(((x + 1.0) * X_RANGE / 2.0, y * Y_SCALE, yaw * YAW_SCALE), dim=-1)


def constant_velocity_poses(motion: torch.Tensor, horizon: int) -> torch.Tensor:
    """``[b, 3]`` frame-to-frame motions (physical) -> ``[b, horizon, 3]`` poses relative to the
    current frame that repeat the motion (SE(2) composition, yaw in degrees, not wrapped): the
    constant-velocity extrapolation, in float64 for float64 motions, else float32 (the one
    implementation: the model's prior and the evaluation's baseline)."""
    motion = motion if motion.dtype == torch.float64 else motion.float()
    dx, dy, dyaw = motion.unbind(-1)
    poses = []
    x = torch.zeros_like(dx)
    y = torch.zeros_like(dy)
    yaw = torch.zeros_like(dyaw)
    for _ in range(int(horizon)):
        th = torch.deg2rad(yaw)
        c, s = torch.cos(th), torch.sin(th)
        x, y, yaw = x + c * dx - s * dy, y + s * dx + c * dy, yaw + dyaw
        poses.append(torch.stack((x, y, yaw), dim=-1))
    return torch.stack(poses, dim=1)
