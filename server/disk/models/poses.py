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


# the units of :func:`motion_features`, measured on the world's training scenes (5 Hz): the
# spread of a frame-to-frame motion about its centre (x, y [m], yaw [deg]) and of its change from
# one frame to the next
MOTION_CENTER = (2.25, 0.0, 0.0)
MOTION_UNIT = (0.6, 0.015, 0.6)
MOTION_CHANGE_UNIT = (0.012, 0.0025, 0.12)


def motion_features(motions: torch.Tensor) -> torch.Tensor:
    """``[b, n, 3]`` the latest ``n`` frame-to-frame motions (physical, oldest first) ->
    ``[b, n, 3]`` features of order one: the last motion about :data:`MOTION_CENTER` in
    :data:`MOTION_UNIT`, then, for each earlier motion ``k`` frames back, the mean change per frame
    since it, ``(last - motion) / k``, in :data:`MOTION_CHANGE_UNIT`."""
    m = motions.float()
    n = m.shape[1]
    last = m[:, -1]
    center, unit, change = (torch.tensor(v, device=m.device) for v in (MOTION_CENTER, MOTION_UNIT, MOTION_CHANGE_UNIT))
    rows = [(last - center) / unit]
    for k in range(1, n):
        rows.append((last - m[:, -1 - k]) / (k * change))
    return torch.stack(rows, dim=1)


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
