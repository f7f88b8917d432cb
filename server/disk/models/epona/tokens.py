"""Epona's pose tokenizer and trajectory normalisation, written by us with Epona's exact constants.

Epona feeds the ego motion of each frame to its MST as three continuous *indices* (not integers:
nothing is rounded), obtained from the pose relative to the previous frame by a shift, a scale and a
clip to ``[0, vocab_size]``:

======  =======================  ===============================================  =================
axis    physical unit            index                                            index 0 .. vocab
======  =======================  ===============================================  =================
x       metres (forward)         ``x * vocab / 8``                                x in [0, 8]
y       metres (left)            ``(y - y_min) * vocab / 1``                      y in [y_min, y_min + 1]
yaw     degrees                  ``(yaw - yaw_min) * vocab / 16``                 yaw in [yaw_min, yaw_min + 16]
======  =======================  ===============================================  =================

with ``y_min = -0.5 + (1 / vocab) / 2`` and ``yaw_min = -8 + (16 / vocab) / 2`` (Epona centres the
ranges on half a bin). Out-of-range values saturate at 0 or ``vocab`` (Epona's clip, kept as is: a
pose beyond the range is the range's end, by design of the model, not an input error). The MST then
divides each index by its vocabulary size again (:mod:`disk.models.epona.stt`), so what it sees is
``x / 8``, ``(y - y_min) / 1``, ``(yaw - yaw_min) / 16`` clipped to ``[0, 1]``: the vocabulary sizes
cancel but for the half-bin shifts and float rounding.

The trajectory TrajDiT samples is normalised per channel, ``x -> 2 x / pose_x_bound - 1``,
``y -> y / pose_y_bound``, ``yaw -> yaw / yaw_bound`` (:func:`normalize_traj`), and mapped back with
:func:`denormalize_traj`. Unlike Epona's methods these return new tensors and leave their input alone.
"""

from __future__ import annotations

import torch

from .config import EponaConfig

# the physical extent of each index range (Epona's tokenizer constants)
POSE_X_RANGE = 8.0  # metres, starting at 0
POSE_Y_RANGE = 1.0  # metres, centred on 0 (shifted by half a bin)
YAW_RANGE = 16.0  # degrees, centred on 0 (shifted by half a bin)


def poses_to_indices(poses: torch.Tensor, x_vocab_size: int = 128, y_vocab_size: int = 128) -> torch.Tensor:
    """``poses [..., 2]`` (x, y in metres, relative to the previous frame) -> float32 indices
    ``[..., 2]`` in ``[0, x_vocab_size]`` and ``[0, y_vocab_size]`` (Epona's ``poses_to_indices``;
    computed in the input's dtype, then cast, as Epona does)."""
    if poses.shape[-1:] != (2,):
        raise ValueError(f"poses must have shape [..., 2] (x, y), got {tuple(poses.shape)}")
    y_min = -POSE_Y_RANGE / 2 + (POSE_Y_RANGE / y_vocab_size) / 2
    x, y = poses[..., 0], poses[..., 1]
    ix = (x * x_vocab_size / POSE_X_RANGE).clip(0, x_vocab_size).to(torch.float32)
    iy = ((y - y_min) * y_vocab_size / POSE_Y_RANGE).clip(0, y_vocab_size).to(torch.float32)
    return torch.stack((ix, iy), dim=-1)


def yaws_to_indices(yaws: torch.Tensor, yaw_vocab_size: int = 512) -> torch.Tensor:
    """``yaws [...]`` (degrees, relative to the previous frame; Epona passes ``[b, T, 1]``) ->
    float32 indices of the same shape in ``[0, yaw_vocab_size]`` (Epona's ``yaws_to_indices``)."""
    yaw_min = -YAW_RANGE / 2.0 + (YAW_RANGE / yaw_vocab_size) / 2.0
    return ((yaws - yaw_min) * yaw_vocab_size / YAW_RANGE).clip(0, yaw_vocab_size).to(torch.float32)


def _check_traj(traj: torch.Tensor) -> None:
    if traj.shape[-1] < 3:
        raise ValueError(f"trajectory must have shape [..., 3] (x, y, yaw), got {tuple(traj.shape)}")


def normalize_traj(traj: torch.Tensor, cfg: EponaConfig) -> torch.Tensor:
    """``traj [..., 3]`` (x, y metres, yaw degrees) -> TrajDiT's normalised channels (a new tensor;
    channels after the third, if any, are passed through as Epona does)."""
    _check_traj(traj)
    x = 2 * traj[..., 0:1] / cfg.pose_x_bound - 1
    y = traj[..., 1:2] / cfg.pose_y_bound
    yaw = traj[..., 2:3] / cfg.yaw_bound
    return torch.cat((x, y, yaw, traj[..., 3:]), dim=-1)


def denormalize_traj(traj: torch.Tensor, cfg: EponaConfig) -> torch.Tensor:
    """The inverse of :func:`normalize_traj` (a new tensor)."""
    _check_traj(traj)
    x = (traj[..., 0:1] + 1) * cfg.pose_x_bound / 2
    y = traj[..., 1:2] * cfg.pose_y_bound
    yaw = traj[..., 2:3] * cfg.yaw_bound
    return torch.cat((x, y, yaw, traj[..., 3:]), dim=-1)
