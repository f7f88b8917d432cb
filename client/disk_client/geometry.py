"""SE(2) pose helpers in Epona's convention.

A pose is ``(x, y, yaw)``: ``x`` forward [m], ``y`` lateral [m, positive = left], ``yaw`` [deg,
positive = left turn, i.e. counter-clockwise]. ``compose(a, b)`` reads "frame ``b`` given in frame
``a``", so a chain of frame-to-frame motions is composed from left to right.

Every function works on the last axis of an array of shape ``[..., 3]`` and broadcasts over the
leading axes. The arithmetic is float64; the result keeps the input's floating dtype (float32 in,
float32 out; non-float input gives float64). Torch tensors are accepted too: they are computed in
numpy (no autograd) and returned as a tensor of the input's dtype and device.

Yaw is wrapped to ``[-180, 180)`` by :func:`compose`, :func:`relative` and :func:`inverse`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "wrap_degrees",
    "compose",
    "inverse",
    "relative",
    "transform_points",
    "integrate_deltas",
    "deltas_from_relative",
    "box_corners",
    "boxes_overlap",
]


# -- array plumbing -------------------------------------------------------------------------------
def _as64(a: Any) -> tuple[np.ndarray, Any]:
    """``a`` as a float64 numpy array, and a function that turns a float64 result back into the
    caller's kind of array (numpy with the input's float dtype, or a torch tensor)."""
    if type(a).__module__.startswith("torch"):
        import torch

        t = a
        arr = t.detach().cpu().numpy().astype(np.float64)

        def back(x: np.ndarray) -> Any:
            dtype = t.dtype if t.is_floating_point() else torch.float64
            return torch.from_numpy(np.ascontiguousarray(x)).to(dtype=dtype, device=t.device)

        return arr, back
    arr = np.asarray(a)
    dtype = arr.dtype if np.issubdtype(arr.dtype, np.floating) else np.dtype(np.float64)

    def back_np(x: np.ndarray) -> np.ndarray:
        return x.astype(dtype, copy=False)

    return arr.astype(np.float64, copy=False), back_np


def _check_pose(p: np.ndarray, name: str) -> None:
    if p.shape[-1:] != (3,):
        raise ValueError(f"{name} must have a last axis of size 3 (x, y, yaw), got shape {p.shape}")


def wrap_degrees(angle: Any) -> Any:
    """Angles in degrees wrapped to ``[-180, 180)``."""
    a, back = _as64(angle)
    return back((a + 180.0) % 360.0 - 180.0)


def _compose64(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    th = np.deg2rad(a[..., 2])
    c, s = np.cos(th), np.sin(th)
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    yaw = (a[..., 2] + b[..., 2] + 180.0) % 360.0 - 180.0
    return np.stack(np.broadcast_arrays(x, y, yaw), axis=-1)


def _inverse64(p: np.ndarray) -> np.ndarray:
    th = np.deg2rad(p[..., 2])
    c, s = np.cos(th), np.sin(th)
    x = -(c * p[..., 0] + s * p[..., 1])
    y = s * p[..., 0] - c * p[..., 1]
    yaw = (-p[..., 2] + 180.0) % 360.0 - 180.0
    return np.stack((x, y, yaw), axis=-1)


def _relative64(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    th = np.deg2rad(a[..., 2])
    c, s = np.cos(th), np.sin(th)
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    x = c * dx + s * dy
    y = -s * dx + c * dy
    yaw = (b[..., 2] - a[..., 2] + 180.0) % 360.0 - 180.0
    return np.stack(np.broadcast_arrays(x, y, yaw), axis=-1)


# -- public API -----------------------------------------------------------------------------------
def compose(a: Any, b: Any) -> Any:
    """``a ∘ b``: the pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame."""
    a64, back = _as64(a)
    b64, _ = _as64(b)
    _check_pose(a64, "a")
    _check_pose(b64, "b")
    return back(_compose64(a64, b64))


def inverse(p: Any) -> Any:
    """The inverse transform: ``compose(p, inverse(p)) == 0``."""
    p64, back = _as64(p)
    _check_pose(p64, "p")
    return back(_inverse64(p64))


def relative(a: Any, b: Any) -> Any:
    """The pose ``b`` expressed in frame ``a`` (both given in the same parent frame):
    ``inverse(a) ∘ b``."""
    a64, back = _as64(a)
    b64, _ = _as64(b)
    _check_pose(a64, "a")
    _check_pose(b64, "b")
    return back(_relative64(a64, b64))


def transform_points(pose: Any, points: Any) -> Any:
    """Points ``[..., 2]`` (x, y) given in frame ``pose`` -> the parent frame."""
    p64, _ = _as64(pose)
    q64, back = _as64(points)
    th = np.deg2rad(p64[..., 2])
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    x = p64[..., 0:1] + c * q64[..., 0:1] - s * q64[..., 1:2]
    y = p64[..., 1:2] + s * q64[..., 0:1] + c * q64[..., 1:2]
    return back(np.concatenate((x, y), axis=-1))


def integrate_deltas(deltas: Any) -> Any:
    """Frame-to-frame motions ``[n, 3]`` (delta ``i`` is frame ``i`` in frame ``i-1``, the start
    being frame ``-1``) -> the poses of frames ``0..n-1`` relative to the start ``[n, 3]``.

    Leading batch axes are allowed: ``[..., n, 3]``."""
    d, back = _as64(deltas)
    _check_pose(d, "deltas")
    if d.ndim < 2:
        raise ValueError(f"deltas must be [..., n, 3], got shape {d.shape}")
    out = np.empty_like(d)
    cur = np.zeros(d.shape[:-2] + (3,), dtype=np.float64)
    for i in range(d.shape[-2]):
        cur = _compose64(cur, d[..., i, :])
        out[..., i, :] = cur
    return back(out)


def deltas_from_relative(poses: Any) -> Any:
    """Inverse of :func:`integrate_deltas`: poses ``[..., n, 3]`` relative to a start frame ->
    the frame-to-frame motions (the first one is ``poses[0]`` itself)."""
    p, back = _as64(poses)
    _check_pose(p, "poses")
    if p.ndim < 2:
        raise ValueError(f"poses must be [..., n, 3], got shape {p.shape}")
    if p.shape[-2] == 0:
        return back(p.copy())
    prev = np.concatenate((np.zeros_like(p[..., :1, :]), p[..., :-1, :]), axis=-2)
    return back(_relative64(prev, p))


# -- oriented boxes -------------------------------------------------------------------------------
def box_corners(boxes: Any) -> np.ndarray:
    """Oriented boxes ``[..., 5]`` (x, y, yaw [deg], length, width; centred on (x, y)) -> their
    corners ``[..., 4, 2]`` (front-left, front-right, rear-right, rear-left)."""
    b = np.asarray(boxes, dtype=np.float64)
    th = np.deg2rad(b[..., 2])
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    hl, hw = 0.5 * b[..., 3:4], 0.5 * b[..., 4:5]
    lx = np.array([1.0, 1.0, -1.0, -1.0]) * hl
    ly = np.array([1.0, -1.0, -1.0, 1.0]) * hw
    x = b[..., 0:1] + c * lx - s * ly
    y = b[..., 1:2] + s * lx + c * ly
    return np.stack((x, y), axis=-1)


def boxes_overlap(a: Any, b: Any) -> np.ndarray:
    """Whether oriented boxes ``a [..., 5]`` and ``b [..., 5]`` (broadcast) overlap: the
    separating-axis test on the four edge normals (touching counts as no overlap)."""
    ca, cb = box_corners(a), box_corners(b)
    ca, cb = np.broadcast_arrays(ca, cb)
    out = np.ones(ca.shape[:-2], dtype=bool)
    for corners in (ca, cb):
        for e in (0, 1):
            edge = corners[..., e + 1, :] - corners[..., e, :]
            axis = np.stack((-edge[..., 1], edge[..., 0]), axis=-1)[..., None, :]  # [..., 1, 2]
            pa = (ca * axis).sum(-1)
            pb = (cb * axis).sum(-1)
            sep = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
            out &= ~sep
    return out
