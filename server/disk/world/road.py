"""The road: its reference line from a curvature profile, lanes, markings and edges, and the static
roadside props (posts and trees) placed along it.

Coordinates: world frame = the ego frame of time step 0 at ``s = 0`` of the road's reference line,
``x`` forward, ``y`` left, ``z`` up, yaw in degrees counter-clockwise (Epona's convention)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class CurveSegment:
    """A piece of road of constant curvature: ``length`` [m], ``curvature`` [1/m], positive = left."""

    length: float
    curvature: float = 0.0

    @classmethod
    def straight(cls, length: float) -> CurveSegment:
        return cls(float(length), 0.0)

    @classmethod
    def arc(cls, length: float, radius: float, left: bool) -> CurveSegment:
        return cls(float(length), (1.0 if left else -1.0) / float(radius))


class CurvatureProfile:
    """Curvature as a function of arc length: segments laid end to end from ``s = 0``, blended
    with a smoothstep over ``transition`` metres around each boundary (a clothoid-like easing, so
    heading is C1 and curvature continuous). Before ``s = 0`` and after the last segment the first
    and last curvatures continue."""

    def __init__(self, segments: Sequence[CurveSegment], transition: float = 25.0) -> None:
        if not segments:
            raise ValueError("a curvature profile needs at least one segment")
        self.segments = tuple(segments)
        self.transition = float(transition)
        lengths = np.array([seg.length for seg in self.segments], dtype=np.float64)
        if np.any(lengths <= 0):
            raise ValueError("segment lengths must be positive")
        self._k = np.array([seg.curvature for seg in self.segments], dtype=np.float64)
        self._bounds = np.cumsum(lengths)[:-1]
        # blend width at each boundary: at most half of each neighbouring segment
        self._widths = np.array(
            [min(self.transition, lengths[j], lengths[j + 1]) for j in range(len(lengths) - 1)],
            dtype=np.float64,
        )
        self.length = float(lengths.sum())

    def __call__(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        k = np.full(s.shape, self._k[0])
        for j, b in enumerate(self._bounds):
            w = max(self._widths[j], 1e-6)
            k = k + (self._k[j + 1] - self._k[j]) * smoothstep((s - (b - 0.5 * w)) / w)
        return k


@dataclass(frozen=True)
class LaneMarking:
    """A painted line at lateral ``offset`` [m] from the reference line (left positive); dashed
    lines repeat ``dash`` metres of paint every ``dash + gap`` metres, shifted by ``phase``."""

    offset: float
    width: float = 0.15
    dashed: bool = False
    dash: float = 3.0
    gap: float = 6.0
    phase: float = 0.0


class Road:
    """A road along a :class:`CurvatureProfile`, tabulated every ``ds`` metres on
    ``[start, length]`` (the reference line passes through the world origin at ``s = 0`` with
    heading 0).

    ``num_lanes`` lanes of ``lane_width`` metres lie symmetrically about the reference line; lane 0
    is the rightmost. ``markings`` defaults to solid edge lines and dashed lines between lanes.
    """

    def __init__(
        self,
        curvature: CurvatureProfile,
        length: float,
        lane_width: float = 3.5,
        num_lanes: int = 2,
        ds: float = 0.5,
        start: float = -100.0,
        markings: Sequence[LaneMarking] | None = None,
        shoulder_width: float = 0.7,
        dash_phase: float = 0.0,
    ) -> None:
        if num_lanes < 1:
            raise ValueError("a road needs at least one lane")
        self.curvature = curvature
        self.lane_width = float(lane_width)
        self.num_lanes = int(num_lanes)
        self.shoulder_width = float(shoulder_width)
        self.ds = float(ds)
        n_back = int(math.ceil(-min(start, 0.0) / ds))
        self.start = -n_back * self.ds
        n = n_back + int(math.ceil(max(length, ds) / ds)) + 1
        s = self.start + self.ds * np.arange(n, dtype=np.float64)
        k = curvature(s)
        heading = np.concatenate(([0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * self.ds)))
        heading -= heading[n_back]
        mid = 0.5 * (heading[1:] + heading[:-1])
        x = np.concatenate(([0.0], np.cumsum(np.cos(mid) * self.ds)))
        y = np.concatenate(([0.0], np.cumsum(np.sin(mid) * self.ds)))
        x -= x[n_back]
        y -= y[n_back]
        self.s = s
        self.kappa = k
        self._table = np.stack((x, y, heading), axis=-1)  # [n, 3]: x, y, heading [rad]
        self.end = float(s[-1])
        if markings is None:
            markings = self.default_markings(dash_phase)
        self.markings = tuple(markings)

    # -- lanes ---------------------------------------------------------------------------------
    @property
    def half_width(self) -> float:
        return 0.5 * self.num_lanes * self.lane_width

    def lane_center(self, lane: int) -> float:
        """The lateral offset of the centre of lane ``lane`` (0 = rightmost)."""
        if not 0 <= lane < self.num_lanes:
            raise ValueError(f"lane must be in [0, {self.num_lanes - 1}], got {lane}")
        return -self.half_width + (lane + 0.5) * self.lane_width

    def default_markings(self, dash_phase: float = 0.0) -> list[LaneMarking]:
        edge = 0.2
        out = [
            LaneMarking(-self.half_width + 0.5 * edge, width=edge),
            LaneMarking(self.half_width - 0.5 * edge, width=edge),
        ]
        for j in range(1, self.num_lanes):
            out.append(LaneMarking(-self.half_width + j * self.lane_width, width=0.15, dashed=True, phase=dash_phase))
        return out

    # -- the reference line --------------------------------------------------------------------
    def centerline(self, s: np.ndarray) -> np.ndarray:
        """``[..., 3]``: x, y, heading [rad] of the reference line at arc lengths ``s`` (linear
        interpolation of the table; clamped to the tabulated range)."""
        s = np.asarray(s, dtype=np.float64)
        f = np.clip((s - self.start) / self.ds, 0.0, len(self.s) - 1.000001)
        i = f.astype(np.int64)
        w = (f - i)[..., None]
        return self._table[i] * (1.0 - w) + self._table[i + 1] * w

    def points(self, s: np.ndarray, offset: np.ndarray | float = 0.0) -> np.ndarray:
        """World ``[..., 2]`` points at arc length ``s`` and lateral ``offset`` (left positive)."""
        c = self.centerline(s)
        off = np.asarray(offset, dtype=np.float64)
        return np.stack((c[..., 0] - np.sin(c[..., 2]) * off, c[..., 1] + np.cos(c[..., 2]) * off), axis=-1)

    def poses(self, s: np.ndarray, offset: np.ndarray | float = 0.0) -> np.ndarray:
        """World poses ``[..., 3]`` (x, y, yaw [deg]) parallel to the road at ``(s, offset)``."""
        c = self.centerline(s)
        p = self.points(s, offset)
        return np.concatenate((p, np.rad2deg(c[..., 2:3])), axis=-1)

    def project(
        self, x: np.ndarray, y: np.ndarray, s_guess: np.ndarray | None = None, iterations: int = 3
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates of world points: ``(s, lateral offset, reference heading [rad])``.

        Newton-like steps along the tangent from ``s_guess`` (accurate for points whose nearest
        reference point is within a fraction of the curve radius); without a guess, the nearest
        table point is searched (fine for a handful of points)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if s_guess is None:
            d2 = (x[..., None] - self._table[:, 0]) ** 2 + (y[..., None] - self._table[:, 1]) ** 2
            s = self.s[np.argmin(d2, axis=-1)]
        else:
            s = np.broadcast_to(np.asarray(s_guess, dtype=np.float64), x.shape).copy()
        for _ in range(iterations):
            c = self.centerline(s)
            s = s + (x - c[..., 0]) * np.cos(c[..., 2]) + (y - c[..., 1]) * np.sin(c[..., 2])
        c = self.centerline(s)
        lat = -(x - c[..., 0]) * np.sin(c[..., 2]) + (y - c[..., 1]) * np.cos(c[..., 2])
        return s, lat, c[..., 2]


POST, TREE = 0, 1


@dataclass
class PropSet:
    """Static roadside objects as arrays sorted by arc length (vectorised selection per frame).

    ``kind``: 0 post, 1 tree. ``x, y``: world base position; ``s, offset``: road coordinates;
    ``width`` (post or trunk), ``height`` (post or trunk top), ``crown_z``/``crown_r`` (tree crown
    centre height and radius, 0 for posts), ``tint``: a per-object colour factor."""

    kind: np.ndarray
    s: np.ndarray
    offset: np.ndarray
    x: np.ndarray
    y: np.ndarray
    width: np.ndarray
    height: np.ndarray
    crown_z: np.ndarray
    crown_r: np.ndarray
    tint: np.ndarray

    @classmethod
    def empty(cls) -> PropSet:
        z = np.zeros(0)
        return cls(z.astype(np.int64), z, z, z, z, z, z, z, z, z)

    @classmethod
    def build(cls, road: Road, kind, s, offset, width, height, crown_z, crown_r, tint) -> PropSet:
        s = np.asarray(s, dtype=np.float64)
        order = np.argsort(s, kind="stable")
        cols = (offset, width, height, crown_z, crown_r, tint)
        arrays = [np.asarray(a, dtype=np.float64)[order] for a in cols]
        s = s[order]
        xy = road.points(s, arrays[0])
        return cls(np.asarray(kind, dtype=np.int64)[order], s, arrays[0], xy[:, 0], xy[:, 1], *arrays[1:])

    def __len__(self) -> int:
        return int(self.kind.size)

    def window(self, s_lo: float, s_hi: float) -> np.ndarray:
        """Indices of the props with ``s_lo <= s < s_hi``."""
        lo, hi = np.searchsorted(self.s, [s_lo, s_hi])
        return np.arange(lo, hi)
