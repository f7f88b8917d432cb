"""The world's front camera (pinhole): the renderer draws through it and the figures project
poses with it (``disk_client.viz.frame_with_trajectory``); ``GET /v1/camera`` reports it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole front camera on the ego: ``height`` metres above the ground, ``forward`` metres
    ahead of the ego origin, pitched down by ``pitch_deg``, horizontal field of view ``hfov_deg``,
    square pixels. Pixel ``(u, v)`` = (column, row); integer coordinates are pixel centres.

    Ego frame: x forward, y left, z up. Camera frame (OpenCV): X right, Y down, Z forward."""

    image_size: tuple[int, int] = (64, 128)
    hfov_deg: float = 70.0
    height: float = 1.5
    pitch_deg: float = 4.0
    forward: float = 0.0

    @property
    def fx(self) -> float:
        return 0.5 * self.image_size[1] / math.tan(math.radians(0.5 * self.hfov_deg))

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return 0.5 * self.image_size[1] - 0.5

    @property
    def cy(self) -> float:
        return 0.5 * self.image_size[0] - 0.5

    @property
    def intrinsics(self) -> np.ndarray:
        """``K`` [3, 3]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def rotation(self) -> np.ndarray:
        """``R`` [3, 3]: ego-frame directions -> camera-frame directions."""
        p = math.radians(self.pitch_deg)
        sp, cp = math.sin(p), math.cos(p)
        return np.array([[0.0, -1.0, 0.0], [-sp, 0.0, -cp], [cp, 0.0, -sp]])

    @property
    def position(self) -> np.ndarray:
        """The camera centre in the ego frame."""
        return np.array([self.forward, 0.0, self.height])

    @property
    def extrinsics(self) -> np.ndarray:
        """``T_cam_from_ego`` [4, 4]: ``p_cam = R (p_ego - c)``."""
        t = np.eye(4)
        r = self.rotation
        t[:3, :3] = r
        t[:3, 3] = -r @ self.position
        return t

    @property
    def horizon_row(self) -> float:
        """The image row of the horizon (points at infinity on the ground plane)."""
        return self.cy - self.fy * math.tan(math.radians(self.pitch_deg))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points ``[..., 3]`` -> pixel coordinates ``[..., 2]`` (u, v) and depth
        ``[...]`` (camera Z; points with depth <= 0 are behind the camera)."""
        p = np.asarray(points, dtype=np.float64)
        pc = (p - self.position) @ self.rotation.T
        z = pc[..., 2]
        safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
        u = self.cx + self.fx * pc[..., 0] / safe
        v = self.cy + self.fy * pc[..., 1] / safe
        return np.stack((u, v), axis=-1), z

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ego-frame ray directions ``[..., 3]`` (not normalised) through pixels ``(u, v)``."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        one = np.ones(np.broadcast(u, v).shape)
        d = np.stack(((u - self.cx) / self.fx, (v - self.cy) / self.fy, one), axis=-1)
        return d @ self.rotation  # R^T applied to row vectors

    def ground(self, u: np.ndarray, v: np.ndarray, max_distance: float = 1e4) -> np.ndarray:
        """Ego-frame ground points ``[..., 2]`` seen through pixels ``(u, v)``; rays at or above
        the horizon are clamped to ``max_distance`` along their horizontal direction."""
        r = self.rays(u, v)
        horiz = np.hypot(r[..., 0], r[..., 1])
        down = np.maximum(-r[..., 2], self.height * horiz / max_distance)
        lam = self.height / down
        return np.stack((self.forward + lam * r[..., 0], lam * r[..., 1]), axis=-1)
