"""A procedural driving world: a road, an ego trajectory on it and a front-camera renderer.

Everything is deterministic by an integer seed. The seed is split (``numpy.random.SeedSequence``)
into independent named streams, one per component (road, speed, props, sky, ...), so that a
component added later draws from its own stream and leaves the existing scenes unchanged.

Layers, each usable alone:

- :class:`CurvatureProfile` -> :class:`Road`: the road's reference line (the middle of the road,
  where the dashed marking of a 2-lane road lies) as a function of arc length ``s``, with a
  piecewise constant curvature blended smoothly (C1) between segments; lanes, markings, edges.
- :class:`SpeedProfile` -> :class:`Trajectory`: the ego speed over time (smooth, bounded
  acceleration) and the ego poses at ``fps`` on the centre of its lane.
- :class:`Camera` and :class:`Renderer`: a pinhole front camera and a vectorised renderer
  (sky with clouds, grass, shoulder, asphalt, lane markings, roadside posts and trees), anti-aliased
  with analytic box filters of every pixel's ground footprint.
- :class:`Scene`: all of the above built from a seed and a :class:`SceneConfig`; the API the
  rollout uses (frames, delta poses, future poses, contexts). :data:`SCENARIOS` names presets.

Coordinates: world frame = the ego frame of time step 0 at ``s = 0`` of the road's reference line,
``x`` forward, ``y`` left, ``z`` up, yaw in degrees counter-clockwise (Epona's convention). The ego
drives on the right-hand lane (lane 0 is the rightmost) by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from disk_client.camera import Camera  # the pinhole model, shared with the client's figures

from .geometry import relative

__all__ = [
    "CurveSegment",
    "CurvatureProfile",
    "LaneMarking",
    "Road",
    "SpeedTransition",
    "SpeedProfile",
    "Trajectory",
    "PropSet",
    "Camera",
    "Palette",
    "SkyParams",
    "Renderer",
    "SceneConfig",
    "SCENARIOS",
    "Scene",
    "RenderedScene",
    "render_scene",
    "scenario_config",
    "LaneChange",
    "Vehicle",
    "Traffic",
    "PALETTES",
    "LIGHTING_WEIGHTS",
    "make_palette",
    "SPLITS",
    "split_seeds",
    "split_of",
    "EGO_LENGTH",
    "EGO_WIDTH",
]

Color = Tuple[float, float, float]

# Independent random streams of one seed (append new ones at the end: never reorder).
_STREAMS = ("road", "speed", "props", "sky", "traffic", "lighting", "events", "spare")


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


# ================================================================================================
# Road
# ================================================================================================
@dataclass(frozen=True)
class CurveSegment:
    """A piece of road of constant curvature: ``length`` [m], ``curvature`` [1/m], positive = left."""

    length: float
    curvature: float = 0.0

    @classmethod
    def straight(cls, length: float) -> "CurveSegment":
        return cls(float(length), 0.0)

    @classmethod
    def arc(cls, length: float, radius: float, left: bool) -> "CurveSegment":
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
            k = k + (self._k[j + 1] - self._k[j]) * _smoothstep((s - (b - 0.5 * w)) / w)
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
        markings: Optional[Sequence[LaneMarking]] = None,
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
            out.append(
                LaneMarking(-self.half_width + j * self.lane_width, width=0.15, dashed=True, phase=dash_phase)
            )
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
        return np.stack(
            (c[..., 0] - np.sin(c[..., 2]) * off, c[..., 1] + np.cos(c[..., 2]) * off), axis=-1
        )

    def poses(self, s: np.ndarray, offset: np.ndarray | float = 0.0) -> np.ndarray:
        """World poses ``[..., 3]`` (x, y, yaw [deg]) parallel to the road at ``(s, offset)``."""
        c = self.centerline(s)
        p = self.points(s, offset)
        return np.concatenate((p, np.rad2deg(c[..., 2:3])), axis=-1)

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        return self.curvature(s)

    def project(
        self, x: np.ndarray, y: np.ndarray, s_guess: Optional[np.ndarray] = None, iterations: int = 3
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


# ================================================================================================
# Ego motion
# ================================================================================================
@dataclass(frozen=True)
class SpeedTransition:
    """A smooth speed change to ``target`` [m/s] from ``start`` [s] over ``duration`` [s]
    (smoothstep in time: the peak acceleration is ``1.5 * |dv| / duration``)."""

    start: float
    duration: float
    target: float


class SpeedProfile:
    """Speed over time: ``v0`` until the first transition, then non-overlapping transitions.
    Speed, distance and acceleration are closed form (exact for any time, negative included)."""

    def __init__(self, v0: float, transitions: Sequence[SpeedTransition] = ()) -> None:
        self.v0 = float(v0)
        self.transitions = tuple(sorted(transitions, key=lambda tr: tr.start))
        v = self.v0
        self._deltas = []
        end = -math.inf
        for tr in self.transitions:
            if tr.start < end - 1e-9:
                raise ValueError("speed transitions must not overlap")
            if tr.duration <= 0 or tr.target < 0:
                raise ValueError("speed transitions need a positive duration and a target >= 0")
            self._deltas.append(tr.target - v)
            v = tr.target
            end = tr.start + tr.duration
        if self.v0 < 0:
            raise ValueError("the speed must be >= 0")

    def speed(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        v = np.full(t.shape, self.v0)
        for tr, dv in zip(self.transitions, self._deltas):
            v = v + dv * _smoothstep((t - tr.start) / tr.duration)
        return v

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        a = np.zeros(t.shape)
        for tr, dv in zip(self.transitions, self._deltas):
            u = np.clip((t - tr.start) / tr.duration, 0.0, 1.0)
            a = a + dv * 6.0 * u * (1.0 - u) / tr.duration
        return a

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Distance travelled since ``t = 0`` (negative before)."""
        t = np.asarray(t, dtype=np.float64)
        d = self.v0 * t
        for tr, dv in zip(self.transitions, self._deltas):
            d = d + dv * (self._ramp(tr, t) - self._ramp(tr, np.zeros(())))
        return d

    @staticmethod
    def _ramp(tr: SpeedTransition, t: np.ndarray) -> np.ndarray:
        """The integral of a unit transition from its start to ``t`` (the smoothstep
        ``3u^2 - 2u^3`` integrates to ``u^3 - u^4 / 2``)."""
        u = np.clip((t - tr.start) / tr.duration, 0.0, 1.0)
        return tr.duration * (u**3 - 0.5 * u**4) + np.maximum(t - tr.start - tr.duration, 0.0)


@dataclass(frozen=True)
class LaneChange:
    """A lane change to lane ``target_lane`` starting at ``start`` [s] and lasting ``duration``
    [s]: the lateral offset follows a quintic smoothstep (zero lateral velocity and acceleration at
    both ends; peak lateral acceleration ``5.77 * lane_width / duration**2``)."""

    start: float
    duration: float
    target_lane: int


def _smootherstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def _smootherstep_d(u: np.ndarray) -> np.ndarray:
    inside = (u > 0.0) & (u < 1.0)
    return np.where(inside, 30.0 * u * u * (1.0 - u) ** 2, 0.0)


class Trajectory:
    """The ego on lane ``lane`` of ``road``, driven by ``speed``, sampled at ``fps``, optionally
    changing lanes (``lane_changes``, non-overlapping :class:`LaneChange`).

    Time step ``i`` is at ``t = i / fps``; poses are tabulated for steps ``-1 .. num_frames - 1``
    (step ``-1`` gives the delta pose of frame 0). The ego starts at ``s = 0``.
    Travelled distance is measured along the ego's lateral offset line (not the reference line), so
    the speed is the ego's own speed on curves too. ``offset`` is the starting lane's offset,
    ``offsets`` the lateral offset of every tabulated step; the yaw is the heading of the actual
    path (road heading plus ``atan2(d offset / dt, speed)``)."""

    first_index = -1

    def __init__(
        self,
        road: Road,
        speed: SpeedProfile,
        lane: int = 0,
        fps: float = 5.0,
        num_frames: int = 600,
        lane_changes: Sequence[LaneChange] = (),
    ) -> None:
        if fps <= 0:
            raise ValueError("fps must be positive")
        self.road = road
        self.speed_profile = speed
        self.lane = lane
        self.offset = road.lane_center(lane)
        self.lane_changes = tuple(sorted(lane_changes, key=lambda lc: lc.start))
        end = -math.inf
        for lc in self.lane_changes:
            road.lane_center(lc.target_lane)
            if lc.start < end - 1e-9 or lc.duration <= 0:
                raise ValueError("lane changes must not overlap and need a positive duration")
            end = lc.start + lc.duration
        self.fps = float(fps)
        self.num_frames = int(num_frames)
        steps = np.arange(self.first_index, self.num_frames, dtype=np.float64)
        self.times = steps / self.fps
        # lane arc length as a function of the reference arc length: dl = (1 - kappa * offset) ds
        dl = (1.0 - 0.5 * (road.kappa[1:] + road.kappa[:-1]) * self.offset) * road.ds
        lane_len = np.concatenate(([0.0], np.cumsum(dl)))
        lane_len -= np.interp(0.0, road.s, lane_len)
        dist = speed.distance(self.times)
        if dist[-1] > lane_len[-1] or dist[0] < lane_len[0]:
            raise ValueError("the road is too short for this trajectory")
        self.s = np.interp(dist, lane_len, road.s)
        self.speeds = speed.speed(self.times)
        if not self.lane_changes:
            self.offsets = np.full(self.times.shape, self.offset)
            self.world_poses = road.poses(self.s, self.offset)  # [num_frames + 1, 3] float64
            return
        off, doff = self.lateral(self.times)
        self.offsets = off
        # along a varying offset line, d/dt [s - offset * H(s)] = v - offset' * H(s) with H the
        # road heading ((1 - kappa offset) ds/dt = v): solve s - offset H(s) = dist - C(t), with
        # C = integral of offset' H dt (trapezoid on a 4x finer time grid), by Newton steps
        fine = 4
        tf = np.linspace(self.times[0], self.times[-1], (len(self.times) - 1) * fine + 1)
        off_f, doff_f = self.lateral(tf)
        dist_f = speed.distance(tf)
        s = np.interp(tf, self.times, self.s)
        for _ in range(3):
            f = doff_f * road.centerline(s)[..., 2]
            corr = np.concatenate(([0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(tf))))
            corr -= np.interp(0.0, tf, corr)
            for _ in range(3):
                c = road.centerline(s)
                k = np.interp(s, road.s, road.kappa)
                s = s + (dist_f - corr - (s - off_f * c[..., 2])) / (1.0 - k * off_f)
        s = s[::fine]
        self.s = s
        poses = road.poses(s, off)
        poses[:, 2] += np.rad2deg(np.arctan2(doff, np.maximum(self.speeds, 0.5)))
        self.world_poses = poses

    def lateral(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lateral offset [m] and its time derivative [m/s] at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        off = np.full(t.shape, self.offset)
        doff = np.zeros(t.shape)
        cur = self.offset
        for lc in self.lane_changes:
            target = self.road.lane_center(lc.target_lane)
            u = (t - lc.start) / lc.duration
            off = off + (target - cur) * _smootherstep(u)
            doff = doff + (target - cur) * _smootherstep_d(u) / lc.duration
            cur = target
        return off, doff

    def offset_at(self, index: np.ndarray | int) -> np.ndarray:
        """The ego's lateral offset from the reference line at time step(s) ``index``."""
        return self.offsets[self._row(index)]

    def _row(self, index: np.ndarray | int) -> np.ndarray:
        idx = np.asarray(index) - self.first_index
        if np.any(idx < 0) or np.any(idx >= len(self.times)):
            raise IndexError(
                f"time step out of range [{self.first_index}, {self.num_frames - 1}]: {index}"
            )
        return idx

    def pose(self, index: np.ndarray | int) -> np.ndarray:
        """World pose(s) of time step(s) ``index`` (float64)."""
        return self.world_poses[self._row(index)]

    def arc_length(self, index: np.ndarray | int) -> np.ndarray:
        return self.s[self._row(index)]

    def speed(self, index: np.ndarray | int) -> np.ndarray:
        return self.speeds[self._row(index)]


# ================================================================================================
# Traffic
# ================================================================================================
VEHICLE_COLORS: Tuple[Color, ...] = (
    (0.70, 0.08, 0.07), (0.10, 0.22, 0.55), (0.86, 0.86, 0.84), (0.55, 0.57, 0.60),
    (0.09, 0.09, 0.10), (0.12, 0.32, 0.18), (0.85, 0.65, 0.10), (0.35, 0.20, 0.12),
)


@dataclass(frozen=True)
class Vehicle:
    """Another vehicle, driving in the ego's direction at lateral ``offset`` from the reference
    line. Its distance along its offset line at time ``t`` is ``D + gap + amp * sin(k D + phase)``
    with ``D`` the ego's travelled distance at ``t + tau``: it follows (with a ``tau`` [s] lead)
    the ego's speed profile, drifting back and forth relative to it (|amp * k| < 1 keeps it moving
    forward; its speed is ``v_ego(t + tau) * (1 + amp k cos(k D + phase))``)."""

    offset: float
    gap: float
    tau: float = 0.0
    amp: float = 0.0
    k: float = 0.0
    phase: float = 0.0
    length: float = 4.5
    width: float = 1.85
    height: float = 1.5
    color: Color = (0.7, 0.1, 0.1)


class Traffic:
    """The vehicles of a scene, tabulated at the ego's time steps ``-1 .. num_frames - 1``.

    ``states``: ``[steps, n, 6]`` world x, y, yaw [deg], length, width, speed [m/s];
    ``s`` / ``offsets``: their road coordinates (reference arc length, lateral offset)."""

    def __init__(self, road: Road, trajectory: Trajectory, vehicles: Sequence[Vehicle] = ()) -> None:
        self.road = road
        self.vehicles = tuple(vehicles)
        self.first_index = trajectory.first_index
        times = trajectory.times
        n, steps = len(self.vehicles), len(times)
        self.states = np.zeros((steps, n, 6))
        self.s = np.zeros((steps, n))
        self.offsets = np.array([v.offset for v in self.vehicles], dtype=np.float64)
        heading = road._table[:, 2]
        sp = trajectory.speed_profile
        for j, veh in enumerate(self.vehicles):
            t = times + veh.tau
            d_ego = sp.distance(t)
            d = d_ego + veh.gap + veh.amp * np.sin(veh.k * d_ego + veh.phase)
            speed = sp.speed(t) * (1.0 + veh.amp * veh.k * np.cos(veh.k * d_ego + veh.phase))
            lane_len = road.s - veh.offset * heading
            sv = np.interp(d, lane_len, road.s)
            pose = road.poses(sv, veh.offset)
            self.s[:, j] = sv
            self.states[:, j, :3] = pose
            self.states[:, j, 3] = veh.length
            self.states[:, j, 4] = veh.width
            self.states[:, j, 5] = speed

    def __len__(self) -> int:
        return len(self.vehicles)

    def world(self, index: int) -> np.ndarray:
        """``[n, 6]`` world states at time step ``index``."""
        i = int(index) - self.first_index
        if not 0 <= i < len(self.states):
            raise IndexError(f"time step {index} out of range")
        return self.states[i]

    def render_boxes(self, index: int) -> np.ndarray:
        """``[n, 9]`` boxes for :meth:`Renderer.render`."""
        st = self.world(index)
        extra = np.array([[v.height, *v.color] for v in self.vehicles], dtype=np.float64).reshape(-1, 4)
        return np.concatenate((st[:, :5], extra), axis=1)


def _conflicts(s_a, lat_a, l_a, w_a, v_a, s_b, lat_b, l_b, w_b, v_b) -> bool:
    """Whether two road users come too close at any tabulated step: overlapping lateral extents
    (plus 0.4 m) and a bumper-to-bumper gap under ``3 m + 0.6 s * speed`` of the faster one."""
    lat_hit = np.abs(lat_a - lat_b) < 0.5 * (w_a + w_b) + 0.4
    gap = np.abs(s_a - s_b) - 0.5 * (l_a + l_b)
    lon_hit = gap < 3.0 + 0.6 * np.maximum(v_a, v_b)
    return bool(np.any(lat_hit & lon_hit))


EGO_LENGTH, EGO_WIDTH = 4.5, 1.9


def _make_traffic(cfg: "SceneConfig", rng: np.random.Generator, road: Road, traj: Trajectory) -> Traffic:
    lo, hi = int(cfg.vehicles[0]), int(cfg.vehicles[1])
    n = int(rng.integers(lo, hi + 1)) if hi > lo else lo
    accepted: list[Vehicle] = []
    tracks: list[tuple] = []
    ego = (traj.s, traj.offsets, EGO_LENGTH, EGO_WIDTH, traj.speeds)
    for _ in range(n):
        for _try in range(4):
            lane = int(rng.integers(road.num_lanes))
            same = lane == traj.lane
            tau = float(rng.uniform(0.5, 2.5)) if rng.random() < 0.5 else 0.0
            wavelength = float(rng.uniform(150.0, 600.0))
            k = 2 * math.pi / wavelength
            gap = float(rng.uniform(22.0, 90.0)) if same else float(rng.uniform(-40.0, 100.0))
            amp_max = min(0.3 / k, 30.0, gap - 20.0) if same else min(0.3 / k, 30.0)
            amp = float(rng.uniform(0.0, max(amp_max, 0.0)))
            big = rng.random() < 0.15
            length = float(rng.uniform(6.0, 8.0) if big else rng.uniform(3.9, 5.0))
            width = float(rng.uniform(2.1, 2.4) if big else rng.uniform(1.7, 1.95))
            height = float(rng.uniform(2.3, 3.0) if big else rng.uniform(1.35, 1.7))
            base = np.array(VEHICLE_COLORS[int(rng.integers(len(VEHICLE_COLORS)))])
            color = tuple(float(c) for c in np.clip(base * rng.uniform(0.9, 1.1, 3), 0.0, 1.0))
            veh = Vehicle(
                offset=road.lane_center(lane) + float(rng.uniform(-0.15, 0.15)), gap=gap, tau=tau, amp=amp,
                k=k, phase=float(rng.uniform(0, 2 * math.pi)), length=length, width=width, height=height,
                color=color,  # type: ignore[arg-type]
            )
            tr = Traffic(road, traj, [veh])
            track = (tr.s[:, 0], np.full(tr.s.shape[0], veh.offset), length, width, tr.states[:, 0, 5])
            if _conflicts(*ego, *track) or any(_conflicts(*t, *track) for t in tracks):
                continue
            accepted.append(veh)
            tracks.append(track)
            break
    return Traffic(road, traj, accepted)


def _make_lane_changes(cfg: "SceneConfig", rng: np.random.Generator, road: Road, traj: Trajectory) -> list:
    """Lane changes of one scene: with probability ``lane_change_prob`` a series of them (to the
    neighbouring lane and back), spaced ``lane_change_gap`` seconds apart, each only where the
    ego is fast enough (> 4 m/s) and the curve plus the lane change stay under 3.5 m/s^2 of lateral
    acceleration."""
    if road.num_lanes < 2 or rng.random() >= cfg.lane_change_prob:
        return []
    out = []
    lane = traj.lane
    horizon = traj.times[-1]
    t = _u(rng, cfg.lane_change_first)
    while t < horizon - 1.0:
        dur = max(_u(rng, cfg.lane_change_duration), math.sqrt(5.77 * road.lane_width / 2.0))
        steps = (np.arange(t, t + dur + 0.2, 0.2) * traj.fps).astype(int) - traj.first_index
        steps = steps[steps < len(traj.times)]
        v = traj.speeds[steps]
        kap = np.abs(np.interp(traj.s[steps], road.s, road.kappa))
        lat_acc = float(np.max(v * v * kap)) + 5.77 * road.lane_width / dur**2
        if steps.size and v.min() > 4.0 and lat_acc <= 3.5:
            target = lane + 1 if lane + 1 < road.num_lanes else lane - 1
            if lane > 0 and rng.random() < 0.5:
                target = lane - 1
            out.append(LaneChange(float(t), float(dur), int(target)))
            lane = target
            t += dur + _u(rng, cfg.lane_change_gap)
        else:
            t += 2.0
    return out


# ================================================================================================
# Props
# ================================================================================================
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
    def empty(cls) -> "PropSet":
        z = np.zeros(0)
        return cls(z.astype(np.int64), z, z, z, z, z, z, z, z, z)

    @classmethod
    def build(cls, road: Road, kind, s, offset, width, height, crown_z, crown_r, tint) -> "PropSet":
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


# ================================================================================================
# Camera and rendering
# ================================================================================================
@dataclass(frozen=True)
class Palette:
    """Colours (RGB in [0, 1]) of the rendered world; a lighting model can swap palettes."""

    sky_zenith: Color = (0.30, 0.50, 0.82)
    sky_horizon: Color = (0.72, 0.81, 0.90)
    cloud: Color = (0.95, 0.96, 0.98)
    grass: Color = (0.30, 0.50, 0.20)
    grass_alt: Color = (0.42, 0.55, 0.22)
    shoulder: Color = (0.50, 0.46, 0.38)
    asphalt: Color = (0.27, 0.27, 0.29)
    marking: Color = (0.93, 0.93, 0.90)
    post: Color = (0.92, 0.92, 0.90)
    post_band: Color = (0.85, 0.30, 0.10)
    trunk: Color = (0.35, 0.25, 0.15)
    foliage: Color = (0.15, 0.38, 0.14)
    fog: Color = (0.72, 0.81, 0.90)
    shadow: Color = (0.06, 0.06, 0.07)
    glass: Color = (0.10, 0.12, 0.15)
    tail_light: Color = (0.78, 0.08, 0.06)
    vehicle_light: float = 1.0  # brightness factor of vehicle bodies
    fog_distance: float = 140.0  # [m] the renderer's fog distance under this lighting
    name: str = "day"

    def scaled(self, k: float, tint: Color = (1.0, 1.0, 1.0)) -> "Palette":
        """All colours times ``k * tint`` (a per-scene exposure and white-balance jitter)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                out[f.name] = tuple(float(min(c * k * t, 1.0)) for c, t in zip(v, tint))
        return replace(self, **out)


# Lighting presets (the scene draws one per seed from its lighting stream, see ``LIGHTING_WEIGHTS``).
PALETTES: Dict[str, Palette] = {
    "day": Palette(),
    "bright": Palette(
        sky_zenith=(0.16, 0.40, 0.86), sky_horizon=(0.62, 0.78, 0.95), grass=(0.33, 0.55, 0.19),
        grass_alt=(0.45, 0.60, 0.22), asphalt=(0.31, 0.31, 0.33), fog=(0.66, 0.79, 0.94),
        vehicle_light=1.05, fog_distance=190.0, name="bright",
    ),
    "overcast": Palette(
        sky_zenith=(0.54, 0.57, 0.62), sky_horizon=(0.77, 0.79, 0.81), cloud=(0.66, 0.68, 0.71),
        grass=(0.27, 0.40, 0.21), grass_alt=(0.34, 0.44, 0.23), shoulder=(0.45, 0.43, 0.38),
        asphalt=(0.29, 0.29, 0.30), marking=(0.82, 0.82, 0.80), post=(0.80, 0.80, 0.78),
        foliage=(0.14, 0.30, 0.13), fog=(0.75, 0.77, 0.79), shadow=(0.16, 0.16, 0.17),
        vehicle_light=0.85, fog_distance=100.0, name="overcast",
    ),
    "dusk": Palette(
        sky_zenith=(0.18, 0.22, 0.44), sky_horizon=(0.93, 0.58, 0.34), cloud=(0.80, 0.50, 0.42),
        grass=(0.19, 0.29, 0.13), grass_alt=(0.25, 0.32, 0.14), shoulder=(0.36, 0.31, 0.26),
        asphalt=(0.19, 0.18, 0.20), marking=(0.78, 0.72, 0.62), post=(0.78, 0.72, 0.64),
        post_band=(0.80, 0.28, 0.10), trunk=(0.24, 0.16, 0.10), foliage=(0.10, 0.22, 0.10),
        fog=(0.70, 0.50, 0.38), shadow=(0.05, 0.04, 0.05), tail_light=(1.0, 0.18, 0.10),
        vehicle_light=0.65, fog_distance=120.0, name="dusk",
    ),
    "haze": Palette(
        sky_zenith=(0.52, 0.60, 0.72), sky_horizon=(0.84, 0.84, 0.81), cloud=(0.90, 0.90, 0.88),
        grass=(0.33, 0.46, 0.25), grass_alt=(0.42, 0.50, 0.27), asphalt=(0.32, 0.32, 0.33),
        fog=(0.84, 0.84, 0.81), shadow=(0.18, 0.18, 0.19), vehicle_light=0.95, fog_distance=70.0,
        name="haze",
    ),
}
LIGHTING_WEIGHTS: Dict[str, float] = {"day": 0.35, "bright": 0.15, "overcast": 0.25, "dusk": 0.12, "haze": 0.13}


def make_palette(rng: np.random.Generator, lighting: str = "random") -> Palette:
    """A palette for one scene: a preset (``lighting``, or drawn with ``LIGHTING_WEIGHTS`` when
    ``"random"``) with a small exposure (x0.92..1.08) and white-balance jitter."""
    names = list(LIGHTING_WEIGHTS)
    w = np.array([LIGHTING_WEIGHTS[n] for n in names])
    pick = names[int(rng.choice(len(names), p=w / w.sum()))]
    if lighting != "random":
        if lighting not in PALETTES:
            raise ValueError(f"unknown lighting {lighting!r}; valid: 'random', {', '.join(sorted(PALETTES))}")
        pick = lighting
    k = float(rng.uniform(0.92, 1.08))
    tint = tuple(float(t) for t in 1.0 + rng.uniform(-0.03, 0.03, 3))
    return PALETTES[pick].scaled(k, tint)  # type: ignore[arg-type]


@dataclass(frozen=True)
class SkyParams:
    """Clouds: soft elliptic puffs at fixed world azimuths ``az`` [rad] and elevations ``el``
    [rad], of half-sizes ``width`` x ``height`` [rad]; they stay put as the ego translates (they are
    at infinity) and slide sideways as it turns."""

    az: Tuple[float, ...] = ()
    el: Tuple[float, ...] = ()
    width: Tuple[float, ...] = ()
    height: Tuple[float, ...] = ()
    opacity: float = 0.8

    @classmethod
    def random(cls, rng: np.random.Generator, clouds: Optional[int] = None) -> "SkyParams":
        n = int(rng.integers(4, 12)) if clouds is None else int(clouds)
        az, el, wd, ht = [], [], [], []
        for _ in range(n):
            a0, e0, size = rng.uniform(0, 2 * np.pi), rng.uniform(0.06, 0.32), rng.uniform(0.06, 0.16)
            for _ in range(int(rng.integers(2, 5))):  # a few puffs per cloud
                az.append(float(a0 + rng.normal(0, 1.2 * size)))
                el.append(float(max(e0 + rng.normal(0, 0.25 * size), 0.03)))
                wd.append(float(size * rng.uniform(0.6, 1.2)))
                ht.append(float(size * rng.uniform(0.25, 0.45)))
        return cls(tuple(az), tuple(el), tuple(wd), tuple(ht), float(rng.uniform(0.6, 0.9)))


# world-anchored grass texture: (kx, ky [rad/m], phase, amplitude)
_GRASS_WAVES = ((0.9, 0.3, 0.3, 0.5), (-0.4, 1.3, 1.7, 0.35), (2.1, -1.2, 4.0, 0.25), (0.15, 0.22, 2.2, 0.6))


class Renderer:
    """Renders the front camera view of a road scene as ``uint8 [H, W, 3]``.

    The per-pixel geometry (ground point in the ego frame, its footprint, its fog, the sky rays) is
    fixed for a camera and precomputed once; a frame then costs a handful of vectorised passes:
    ground pixels -> world -> road coordinates (:meth:`Road.project`) -> box-filtered coverage of
    road, shoulder and markings and a world-anchored texture; sky gradient and clouds; props drawn
    far to near as anti-aliased rectangles and ellipses."""

    def __init__(
        self,
        camera: Optional[Camera] = None,
        palette: Optional[Palette] = None,
        sky: Optional[SkyParams] = None,
        fog_distance: float = 140.0,
        max_distance: float = 400.0,
        prop_distance: float = 160.0,
        antialias: float = 1.2,
        texture: float = 1.0,
    ) -> None:
        self.camera = camera or Camera()
        self.palette = palette or Palette()
        self.sky = sky or SkyParams()
        self.fog_distance = float(fog_distance)
        self.max_distance = float(max_distance)
        self.prop_distance = float(prop_distance)
        self.texture = float(texture)
        self._precompute(float(antialias))

    # -- fixed per-pixel geometry ----------------------------------------------------------------
    def _precompute(self, aa: float) -> None:
        cam = self.camera
        h, w = cam.image_size
        vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        hz = cam.horizon_row
        rows = np.arange(h, dtype=np.float64)
        self.sky_frac = np.clip(hz - (rows - 0.5), 0.0, 1.0)  # [H] fraction of each row above the horizon
        ground_rows = self.sky_frac < 1.0
        sky_rows = self.sky_frac > 0.0
        self._n_sky = int(np.nonzero(sky_rows)[0].max() + 1) if sky_rows.any() else 0
        self._g_row0 = int(np.nonzero(ground_rows)[0].min()) if ground_rows.any() else h

        # ground pixels: rows from the first (partly) ground row down
        gv = vv[self._g_row0 :]
        gu = uu[self._g_row0 :]
        # evaluate the straddling row below the horizon, not at its centre
        gv_eff = np.maximum(gv, hz + 0.25)
        md = self.max_distance
        p = cam.ground(gu, gv_eff, md)
        pl = cam.ground(gu - 0.5, gv_eff, md)
        pr = cam.ground(gu + 0.5, gv_eff, md)
        pu = cam.ground(gu, np.maximum(gv_eff - 0.5, hz + 0.02), md)
        pd = cam.ground(gu, gv_eff + 0.5, md)
        self._gx = p[..., 0].ravel()
        self._gy = p[..., 1].ravel()
        # the pixel's ground footprint as a parallelogram: the ego-frame ground displacement per
        # pixel step across (ju) and down (jv), widened by the anti-aliasing factor
        self._ju = (aa * (pr - pl)).reshape(-1, 2)
        self._jv = (aa * (pd - pu)).reshape(-1, 2)
        dist = np.hypot(p[..., 0] - cam.forward, p[..., 1]).ravel()
        self._fog = (1.0 - np.exp(-dist / self.fog_distance))[:, None]
        self._g_shape = gv.shape

        # sky rays: world-independent elevation, azimuth relative to the ego heading
        if self._n_sky:
            r = cam.rays(uu[: self._n_sky], np.minimum(vv[: self._n_sky], hz))
            self._sky_el = np.arctan2(r[..., 2], np.hypot(r[..., 0], r[..., 1]))
            self._col_az = np.arctan2(r[-1, :, 1], r[-1, :, 0])
            self._row_el = self._sky_el[:, w // 2]
            pal = self.palette
            top = max(float(self._sky_el.max()), 1e-3)
            t = np.clip(self._sky_el / top, 0.0, 1.0)[..., None] ** 0.6
            self._sky_base = (1 - t) * np.array(pal.sky_horizon) + t * np.array(pal.sky_zenith)

    # -- per frame -------------------------------------------------------------------------------
    def _sky(self, yaw_rad: float) -> np.ndarray:
        sky = self.sky
        if not sky.az:
            return self._sky_base
        # puffs are separable Gaussians in (azimuth, elevation); azimuth is taken per column and
        # elevation per row (exact up to the small pitch), so the density is one matrix product
        az = self._col_az + yaw_rad  # [W] world azimuths
        da = np.mod(az[None, :] - np.asarray(sky.az)[:, None] + np.pi, 2 * np.pi) - np.pi  # [n, W]
        ga = np.exp(-((da / np.asarray(sky.width)[:, None]) ** 2))
        de = (self._row_el[:, None] - np.asarray(sky.el)[None, :]) / np.asarray(sky.height)[None, :]
        ge = np.exp(-(de**2))  # [rows, n]
        dens = ge @ ga  # [rows, W]
        c = (sky.opacity * _smoothstep(dens / 0.8) * _smoothstep(self._sky_el / 0.04))[..., None]
        return self._sky_base * (1 - c) + np.array(self.palette.cloud) * c

    def _ground(self, ego_pose: np.ndarray, road: Road, s_hint: float) -> np.ndarray:
        pal = self.palette
        ex, ey, eyaw = float(ego_pose[0]), float(ego_pose[1]), math.radians(float(ego_pose[2]))
        ce, se = math.cos(eyaw), math.sin(eyaw)
        gx, gy = self._gx, self._gy
        wx = ex + ce * gx - se * gy
        wy = ey + se * gx + ce * gy
        s, lat, head = road.project(wx, wy, s_guess=s_hint + gx, iterations=3)
        # footprint extents along the road's axes (the road may run at an angle to the ego's)
        rel = head - eyaw
        cr, sr = np.cos(rel), np.sin(rel)
        ju, jv = self._ju, self._jv
        # the parallelogram projects onto an axis as a trapezoid; a box as wide as the mean of its
        # support and plateau (= the larger of the two edge projections) stands in for it
        lon_u, lon_v = np.abs(cr * ju[:, 0] + sr * ju[:, 1]), np.abs(cr * jv[:, 0] + sr * jv[:, 1])
        lat_u, lat_v = np.abs(-sr * ju[:, 0] + cr * ju[:, 1]), np.abs(-sr * jv[:, 0] + cr * jv[:, 1])
        f_lon = np.maximum(np.maximum(lon_u, lon_v), 1e-3)
        f_lat = np.maximum(np.maximum(lat_u, lat_v), 1e-3)
        f_max = np.maximum(f_lat, f_lon)

        def box(lo: float, hi: float) -> np.ndarray:
            inside = np.minimum(hi, lat + 0.5 * f_lat) - np.maximum(lo, lat - 0.5 * f_lat)
            return np.clip(inside, 0.0, None) / f_lat

        tex = self.texture
        # grass: world-anchored sinusoids, attenuated where the pixel footprint is coarser
        g = np.zeros_like(wx)
        for kx, ky, ph, amp in _GRASS_WAVES:
            k = math.hypot(kx, ky)
            g += amp * np.sin(kx * wx + ky * wy + ph) * np.exp(-0.5 * (k * 0.35 * f_max) ** 2)
        g = np.clip(0.5 + 0.5 * tex * g / 1.2, 0.0, 1.0)[:, None]
        grass = np.array(pal.grass) * (1 - g) + np.array(pal.grass_alt) * g
        # asphalt: faint patches along the road
        a = np.zeros_like(wx)
        for kl, kt, ph, amp in ((0.45, 0.0, 0.5, 0.6), (1.3, 0.9, 2.5, 0.4)):
            k = math.hypot(kl, kt)
            a += amp * np.sin(kl * s + kt * lat + ph) * np.exp(-0.5 * (k * 0.35 * f_max) ** 2)
        asphalt = np.array(pal.asphalt) * (1.0 + 0.06 * tex * a)[:, None]

        hw = road.half_width
        c_outer = box(-hw - road.shoulder_width, hw + road.shoulder_width)[:, None]
        c_road = box(-hw, hw)[:, None]
        col = grass * (1 - c_outer) + np.array(pal.shoulder) * (c_outer - c_road) + asphalt * c_road
        marking = np.array(pal.marking)
        for m in road.markings:
            cov = box(m.offset - 0.5 * m.width, m.offset + 0.5 * m.width)
            if m.dashed:
                period = m.dash + m.gap

                def prim(x: np.ndarray) -> np.ndarray:
                    q = x - m.phase
                    return np.floor(q / period) * m.dash + np.minimum(np.mod(q, period), m.dash)

                cov = cov * (prim(s + 0.5 * f_lon) - prim(s - 0.5 * f_lon)) / f_lon
            if not np.any(cov > 0):
                continue
            cov = cov[:, None]
            col = col * (1 - cov) + marking * cov
        col = col * (1 - self._fog) + np.array(pal.fog) * self._fog
        return col

    def _objects(
        self,
        img: np.ndarray,
        ego_pose: np.ndarray,
        props: Optional[PropSet],
        s_ego: float,
        vehicles: Optional[np.ndarray] = None,
    ) -> None:
        """Props and vehicles, drawn far to near (by the forward distance of their centres)."""
        cam = self.camera
        items: list[tuple[float, int, Any]] = []  # (depth key, 0 prop / 1 vehicle, data)
        if props is not None and len(props):
            idx = props.window(s_ego - 5.0, s_ego + self.prop_distance)
            if idx.size:
                world = np.stack((props.x[idx], props.y[idx], np.zeros(idx.size)), axis=-1)
                local = relative(ego_pose, world)  # [n, 3] ego-frame x, y
                keep = local[:, 0] > cam.forward + 1.5
                for i, loc in zip(idx[keep], local[keep]):
                    items.append((float(loc[0]), 0, (i, loc)))
        if vehicles is not None and len(vehicles):
            v = np.asarray(vehicles, dtype=np.float64)
            local = relative(ego_pose, v[:, :3])
            for row, loc in zip(v, local):
                reach = 0.5 * math.hypot(row[3], row[4])
                if loc[0] + reach < cam.forward + 0.2 or loc[0] - reach > self.prop_distance:
                    continue  # fully behind the camera or beyond the draw distance
                items.append((float(loc[0]), 1, (row, loc)))
        if not items:
            return
        items.sort(key=lambda it: -it[0])
        for _, kind, data in items:
            if kind == 0:
                self._draw_prop(img, props, data[0], data[1])  # type: ignore[arg-type]
            else:
                self._draw_vehicle(img, data[0], data[1])

    def _props(self, img: np.ndarray, ego_pose: np.ndarray, props: PropSet, s_ego: float) -> None:
        self._objects(img, ego_pose, props, s_ego)

    def _draw_vehicle(self, img: np.ndarray, row: np.ndarray, loc: np.ndarray) -> None:
        """A vehicle as a solid box: a soft ground shadow, back-face-culled faces (top lighter, sides
        darker than the body colour), a dark rear window and red tail lights; faces are clipped
        at a near plane in front of the camera and fogged by distance."""
        cam = self.camera
        pal = self.palette
        x, y, yaw = float(loc[0]), float(loc[1]), math.radians(float(loc[2]))
        length, width, height = float(row[3]), float(row[4]), float(row[5])
        body = np.asarray(row[6:9], dtype=np.float64) * pal.vehicle_light
        c, sn = math.cos(yaw), math.sin(yaw)
        fwd, left = np.array([c, sn, 0.0]), np.array([-sn, c, 0.0])
        centre = np.array([x, y, 0.0])
        up = np.array([0.0, 0.0, 1.0])

        def pt(a: float, b: float, z: float) -> np.ndarray:
            return centre + a * fwd + b * left + z * up

        dist = max(math.hypot(x - cam.forward, y), 0.1)
        fog = 1.0 - math.exp(-dist / self.fog_distance)
        fog_col = np.array(pal.fog)

        def fogged(col: np.ndarray) -> np.ndarray:
            return np.clip(col, 0.0, 1.0) * (1 - fog) + fog_col * fog

        hl, hw, h = 0.5 * length, 0.5 * width, height
        eye = cam.position
        # shadow
        sl, sw = hl + 0.25, hw + 0.2
        self._poly3d(img, [pt(sl, sw, 0), pt(sl, -sw, 0), pt(-sl, -sw, 0), pt(-sl, sw, 0)], fogged(np.array(pal.shadow)), 0.6)
        faces = [
            # (outward normal, point on face, corners, colour factor, kind)
            (-fwd, pt(-hl, 0, 0), [pt(-hl, hw, 0), pt(-hl, -hw, 0), pt(-hl, -hw, h), pt(-hl, hw, h)], 1.0, "rear"),
            (fwd, pt(hl, 0, 0), [pt(hl, hw, 0), pt(hl, hw, h), pt(hl, -hw, h), pt(hl, -hw, 0)], 0.9, "front"),
            (left, pt(0, hw, 0), [pt(-hl, hw, 0), pt(-hl, hw, h), pt(hl, hw, h), pt(hl, hw, 0)], 0.72, "side"),
            (-left, pt(0, -hw, 0), [pt(-hl, -hw, 0), pt(hl, -hw, 0), pt(hl, -hw, h), pt(-hl, -hw, h)], 0.72, "side"),
            (up, pt(0, 0, h), [pt(-hl, hw, h), pt(-hl, -hw, h), pt(hl, -hw, h), pt(hl, hw, h)], 1.18, "top"),
        ]
        glass = fogged(np.array(pal.glass))
        for normal, on, corners, k, kind in faces:
            if float(normal @ (eye - on)) <= 1e-6:
                continue  # back face
            self._poly3d(img, corners, fogged(body * k), 1.0)
            if kind == "rear":
                z0, z1, wi = 0.58 * h, 0.9 * h, 0.82 * hw
                self._poly3d(img, [pt(-hl, wi, z0), pt(-hl, -wi, z0), pt(-hl, -wi, z1), pt(-hl, wi, z1)], glass, 1.0)
                tl = fogged(np.array(pal.tail_light))
                for side in (1.0, -1.0):
                    a0, a1 = side * 0.92 * hw, side * 0.62 * hw
                    self._poly3d(img, [pt(-hl, a0, 0.4 * h), pt(-hl, a1, 0.4 * h), pt(-hl, a1, 0.52 * h), pt(-hl, a0, 0.52 * h)], tl, 1.0)
            elif kind == "side":
                b = hw if float(normal @ left) > 0 else -hw
                z0, z1 = 0.58 * h, 0.9 * h
                self._poly3d(img, [pt(-0.75 * hl, b, z0), pt(0.55 * hl, b, z0), pt(0.55 * hl, b, z1), pt(-0.75 * hl, b, z1)], glass, 1.0)

    def _poly3d(self, img: np.ndarray, corners: Sequence[np.ndarray], color: np.ndarray, alpha: float) -> None:
        """Fill a planar convex polygon given by ego-frame corners: clipped against the plane 0.2 m
        in front of the camera, projected and filled with anti-aliased edges."""
        cam = self.camera
        pc = (np.asarray(corners, dtype=np.float64) - cam.position) @ cam.rotation.T
        near = 0.2
        if np.all(pc[:, 2] < near):
            return
        if np.any(pc[:, 2] < near):
            out = []
            n = len(pc)
            for j in range(n):
                a, b = pc[j], pc[(j + 1) % n]
                ina, inb = a[2] >= near, b[2] >= near
                if ina:
                    out.append(a)
                if ina != inb:
                    t = (near - a[2]) / (b[2] - a[2])
                    out.append(a + t * (b - a))
            if len(out) < 3:
                return
            pc = np.asarray(out)
        u = cam.cx + cam.fx * pc[:, 0] / pc[:, 2]
        v = cam.cy + cam.fy * pc[:, 1] / pc[:, 2]
        _fill_polygon(img, u, v, color, alpha)

    def _draw_prop(self, img: np.ndarray, props: PropSet, i: int, loc: np.ndarray) -> None:
        cam = self.camera
        pal = self.palette
        fog_col = np.array(pal.fog)
        h, w = cam.image_size
        x, y = loc[0], loc[1]
        top = props.height[i]
        pts = np.array([[x, y, 0.0], [x, y, top], [x, y, props.crown_z[i]]])
        uv, depth = cam.project(pts)
        if depth[0] <= 0.5:
            return
        scale = cam.fx / depth[0]
        half = 0.5 * props.width[i] * scale
        uc = uv[0, 0]
        reach = max(half, props.crown_r[i] * scale) + 1
        if uc + reach < -0.5 or uc - reach > w - 0.5:
            return
        fog = 1.0 - math.exp(-depth[0] / self.fog_distance)
        tint = props.tint[i]

        def fogged(c: Sequence[float], k: float = 1.0) -> np.ndarray:
            return (np.array(c) * k) * (1 - fog) + fog_col * fog

        if props.kind[i] == POST:
            v_base, v_top = uv[0, 1], uv[1, 1]
            band = v_top + 0.22 * (v_base - v_top)
            _fill_rect(img, uc - half, uc + half, v_top, band, fogged(pal.post_band))
            _fill_rect(img, uc - half, uc + half, band, v_base, fogged(pal.post))
        else:
            _fill_rect(img, uc - half, uc + half, uv[1, 1], uv[0, 1], fogged(pal.trunk, tint))
            r = props.crown_r[i] * scale
            _fill_ellipse(img, uv[2, 0], uv[2, 1], r, 1.25 * r, fogged(pal.foliage, tint))

    def render(
        self,
        ego_pose: np.ndarray,
        road: Road,
        props: Optional[PropSet] = None,
        s_hint: Optional[float] = None,
        vehicles: Optional[np.ndarray] = None,
    ) -> np.ndarray:
        """The front view from world pose ``ego_pose`` (x, y, yaw [deg]) on ``road``.

        ``s_hint``: the ego's arc length on the road (found by search if not given).
        ``vehicles``: world-frame boxes ``[n, 9]`` (x, y, yaw [deg], length, width, height, r, g, b)
        as given by :meth:`Traffic.render_boxes`."""
        ego_pose = np.asarray(ego_pose, dtype=np.float64)
        if s_hint is None:
            s_hint = float(road.project(ego_pose[0:1], ego_pose[1:2])[0][0])
        h, w = self.camera.image_size
        img = np.zeros((h, w, 3), dtype=np.float64)
        img[self._g_row0 :] = self._ground(ego_pose, road, float(s_hint)).reshape(*self._g_shape, 3)
        if self._n_sky:
            # rows fully above the horizon have sky_frac 1; the straddling row blends both
            f = self.sky_frac[: self._n_sky, None, None]
            sky = self._sky(math.radians(float(ego_pose[2])))
            img[: self._n_sky] = sky * f + img[: self._n_sky] * (1.0 - f)
        if (props is not None and len(props)) or (vehicles is not None and len(vehicles)):
            self._objects(img, ego_pose, props, float(s_hint), vehicles)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _coverage_1d(lo: float, hi: float, start: int, stop: int) -> np.ndarray:
    """Coverage of the pixels ``start..stop-1`` (each spanning ``[i - 0.5, i + 0.5]``) by ``[lo, hi]``."""
    c = np.arange(start, stop, dtype=np.float64)
    return np.clip(np.minimum(hi, c + 0.5) - np.maximum(lo, c - 0.5), 0.0, 1.0)


def _fill_rect(img: np.ndarray, u0: float, u1: float, v0: float, v1: float, color: np.ndarray) -> None:
    """Blend an axis-aligned rectangle with exact pixel coverage (sub-pixel widths fade)."""
    h, w = img.shape[:2]
    if u1 < u0:
        u0, u1 = u1, u0
    if v1 < v0:
        v0, v1 = v1, v0
    c0, c1 = max(int(math.floor(u0 + 0.5)), 0), min(int(math.floor(u1 + 0.5)) + 1, w)
    r0, r1 = max(int(math.floor(v0 + 0.5)), 0), min(int(math.floor(v1 + 0.5)) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    a = _coverage_1d(v0, v1, r0, r1)[:, None] * _coverage_1d(u0, u1, c0, c1)[None, :]
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * color


def _fill_polygon(img: np.ndarray, u: np.ndarray, v: np.ndarray, color: np.ndarray, alpha: float = 1.0) -> None:
    """Blend a convex polygon (vertices ``u, v`` in order) with anti-aliased edges: the coverage
    of a pixel is its signed distance to the nearest edge plus one half, clipped to [0, 1]
    (polygons smaller than a pixel fade with their area)."""
    h, w = img.shape[:2]
    c0, c1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, w)
    r0, r1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    un, vn = np.roll(u, -1), np.roll(v, -1)
    area = 0.5 * float(np.sum(u * vn - un * v))
    if abs(area) < 1e-6:
        return
    sign = 1.0 if area > 0 else -1.0
    cols = np.arange(c0, c1, dtype=np.float64)[None, :]
    rows = np.arange(r0, r1, dtype=np.float64)[:, None]
    d = np.full((r1 - r0, c1 - c0), np.inf)
    for j in range(len(u)):
        eu, ev = un[j] - u[j], vn[j] - v[j]
        n = math.hypot(eu, ev)
        if n < 1e-9:
            continue
        # signed distance, positive inside (for a counter-clockwise polygon in (u, v))
        dist = sign * (eu * (rows - v[j]) - ev * (cols - u[j])) / n
        d = np.minimum(d, dist)
    a = np.clip(d + 0.5, 0.0, 1.0) * (alpha * min(1.0, abs(area)))
    if not np.any(a > 0):
        return
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * color


def _fill_ellipse(img: np.ndarray, uc: float, vc: float, rx: float, ry: float, color: np.ndarray) -> None:
    """Blend an anti-aliased ellipse, slightly darker at the bottom (a hint of shading)."""
    h, w = img.shape[:2]
    rx, ry = max(rx, 1e-3), max(ry, 1e-3)
    c0, c1 = max(int(math.floor(uc - rx)), 0), min(int(math.ceil(uc + rx)) + 1, w)
    r0, r1 = max(int(math.floor(vc - ry)), 0), min(int(math.ceil(vc + ry)) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    vv, uu = np.mgrid[r0:r1, c0:c1].astype(np.float64)
    du, dv = (uu - uc) / rx, (vv - vc) / ry
    q = np.sqrt(du * du + dv * dv)
    a = np.clip((1.0 - q) * min(rx, ry) + 0.5, 0.0, 1.0)
    a *= min(1.0, math.pi * rx * ry)  # sub-pixel crowns fade with their area
    shade = (1.0 - 0.18 * np.clip(dv, -1.0, 1.0))[..., None]
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * (color * shade)


# ================================================================================================
# Scene generation
# ================================================================================================
Range = Tuple[float, float]


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the scene generator; ranges are sampled uniformly per seed.

    ``layout``: ``"random"`` (alternating straights and curves of either direction),
    ``"straight"``, ``"left"`` / ``"right"`` (one long curve after a straight), ``"s"`` (a left
    curve followed by a right one). ``speed_mode``: ``"cruise"`` (gentle random speed changes) or
    ``"brake"`` (cruise, then brake to a stop at ``brake_at`` seconds)."""

    num_frames: int = 600
    layout: str = "random"
    lane_width: Range = (3.3, 3.8)
    num_lanes: int = 2
    ego_lane: int = 0
    first_curve_at: Range = (10.0, 30.0)
    straight_length: Range = (40.0, 160.0)
    curve_length: Range = (60.0, 200.0)
    curve_radius: Range = (90.0, 400.0)
    transition: float = 25.0
    speed: Range = (8.0, 14.0)
    speed_change: Range = (-3.0, 3.0)
    speed_hold: Range = (4.0, 10.0)
    max_accel: float = 1.2
    speed_mode: str = "cruise"
    brake_at: Range = (3.0, 5.0)
    brake_decel: Range = (2.0, 3.0)
    post_spacing: Range = (24.0, 26.0)
    tree_spacing: Range = (8.0, 40.0)
    tree_offset: Range = (2.5, 12.0)
    vehicles: Tuple[int, int] = (0, 4)  # number of other vehicles (inclusive range)
    lane_change_prob: float = 0.5
    lane_change_first: Range = (3.0, 15.0)
    lane_change_duration: Range = (3.0, 4.5)
    lane_change_gap: Range = (8.0, 25.0)
    lighting: str = "random"  # "random" or a key of PALETTES

    def with_overrides(self, **overrides: Any) -> "SceneConfig":
        names = {f.name for f in fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown scene parameters {bad}; valid: {sorted(names)}")
        return replace(self, **overrides)


SCENARIOS: Dict[str, Dict[str, Any]] = {
    "random": {},
    "straight": {"layout": "straight"},
    "left_curve": {"layout": "left", "curve_length": (220.0, 320.0), "curve_radius": (90.0, 200.0)},
    "right_curve": {"layout": "right", "curve_length": (220.0, 320.0), "curve_radius": (90.0, 200.0)},
    "s_curve": {"layout": "s", "curve_length": (70.0, 120.0), "curve_radius": (90.0, 180.0)},
    "braking": {"layout": "straight", "speed_mode": "brake", "speed": (11.0, 15.0), "lane_change_prob": 0.0},
    "lane_change": {"lane_change_prob": 1.0, "lane_change_first": (2.0, 4.0), "lane_change_gap": (6.0, 12.0)},
    "traffic": {"vehicles": (3, 4)},
}

# Train / validation split by seed range (half-open ``[lo, hi)``).
SPLITS: Dict[str, Tuple[int, int]] = {"train": (0, 1_000_000), "val": (1_000_000, 2_000_000)}


def split_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """``n`` consecutive seeds of ``split`` starting ``offset`` seeds into its range."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    lo, hi = SPLITS[split]
    if n < 0 or offset < 0 or lo + offset + n > hi:
        raise ValueError(f"seeds [{lo + offset}, {lo + offset + n}) leave the {split} range [{lo}, {hi})")
    return list(range(lo + offset, lo + offset + n))


def split_of(seed: int) -> str:
    """The split whose seed range holds ``seed``."""
    for name, (lo, hi) in SPLITS.items():
        if lo <= int(seed) < hi:
            return name
    raise ValueError(f"seed {seed} is in no split ({SPLITS})")


def scenario_config(name: str) -> SceneConfig:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(sorted(SCENARIOS))}")
    return SceneConfig().with_overrides(**SCENARIOS[name])


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _make_speed(cfg: SceneConfig, rng: np.random.Generator, duration: float) -> SpeedProfile:
    v0 = _u(rng, cfg.speed)
    if cfg.speed_mode == "brake":
        t0 = _u(rng, cfg.brake_at)
        decel = _u(rng, cfg.brake_decel)
        return SpeedProfile(v0, [SpeedTransition(t0, 1.5 * v0 / decel, 0.0)])
    if cfg.speed_mode != "cruise":
        raise ValueError(f"unknown speed_mode {cfg.speed_mode!r}; valid: 'cruise', 'brake'")
    lo, hi = cfg.speed[0] - 2.0, cfg.speed[1] + 2.0
    transitions = []
    t, v = _u(rng, (2.0, 4.0)), v0
    while t < duration:
        target = float(np.clip(v + _u(rng, cfg.speed_change), max(lo, 1.0), hi))
        accel = _u(rng, (0.4, cfg.max_accel))
        # peak jerk of a smoothstep transition is 6 |dv| / T^2: keep it under 2 m/s^3
        dur = max(1.5 * abs(target - v) / accel, math.sqrt(3.0 * abs(target - v)), 0.5)
        transitions.append(SpeedTransition(t, dur, target))
        v = target
        t += dur + _u(rng, cfg.speed_hold)
    return SpeedProfile(v0, transitions)


def _make_curvature(cfg: SceneConfig, rng: np.random.Generator, needed: float) -> CurvatureProfile:
    first = _u(rng, cfg.first_curve_at)
    segs: list[CurveSegment] = []
    if cfg.layout == "straight":
        segs = [CurveSegment.straight(needed)]
    elif cfg.layout in ("left", "right"):
        segs = [
            CurveSegment.straight(first),
            CurveSegment.arc(_u(rng, cfg.curve_length), _u(rng, cfg.curve_radius), cfg.layout == "left"),
        ]
    elif cfg.layout == "s":
        segs = [
            CurveSegment.straight(first),
            CurveSegment.arc(_u(rng, cfg.curve_length), _u(rng, cfg.curve_radius), True),
            CurveSegment.straight(_u(rng, (10.0, 30.0))),
            CurveSegment.arc(_u(rng, cfg.curve_length), _u(rng, cfg.curve_radius), False),
        ]
    elif cfg.layout == "random":
        segs = [CurveSegment.straight(first)]
        total = first
        while total < needed:
            length, radius = _u(rng, cfg.curve_length), _u(rng, cfg.curve_radius)
            seg = CurveSegment.arc(length, radius, left=bool(rng.random() < 0.5))
            segs.append(seg)
            segs.append(CurveSegment.straight(_u(rng, cfg.straight_length)))
            total += seg.length + segs[-1].length
    else:
        raise ValueError(f"unknown layout {cfg.layout!r}; valid: 'random', 'straight', 'left', 'right', 's'")
    total = sum(seg.length for seg in segs)
    if segs[-1].curvature != 0.0 or total < needed:
        segs.append(CurveSegment.straight(max(needed - total, 0.0) + 50.0))
    return CurvatureProfile(segs, transition=cfg.transition)


def _make_props(cfg: SceneConfig, rng: np.random.Generator, road: Road, s_max: float) -> PropSet:
    kinds, ss, offs, widths, heights, cz, cr, tints = [], [], [], [], [], [], [], []
    edge = road.half_width + road.shoulder_width
    s_min = -30.0
    # delineator posts: regular spacing on both sides, just beyond the shoulder
    if cfg.post_spacing[1] > 0:
        spacing = _u(rng, cfg.post_spacing)
        for side in (-1.0, 1.0):
            phase = _u(rng, (0.0, spacing))
            s = np.arange(s_min + phase, s_max, spacing)
            kinds.append(np.full(s.size, POST))
            ss.append(s)
            offs.append(side * (edge + 0.5) + np.zeros(s.size))
            widths.append(np.full(s.size, 0.14))
            heights.append(np.full(s.size, 1.0))
            cz.append(np.zeros(s.size))
            cr.append(np.zeros(s.size))
            tints.append(np.ones(s.size))
    # trees: random gaps, distances from the road, sizes and tints
    if cfg.tree_spacing[1] > 0:
        for side in (-1.0, 1.0):
            most = int((s_max - s_min) / cfg.tree_spacing[0]) + 2
            gaps = rng.uniform(cfg.tree_spacing[0], cfg.tree_spacing[1], most)
            s = s_min + np.cumsum(gaps)
            s = s[s < s_max]
            n = s.size
            kinds.append(np.full(n, TREE))
            ss.append(s)
            offs.append(side * (edge + rng.uniform(cfg.tree_offset[0], cfg.tree_offset[1], n)))
            crown = rng.uniform(1.2, 2.6, n)
            trunk_top = rng.uniform(1.5, 3.0, n)
            widths.append(rng.uniform(0.25, 0.45, n))
            heights.append(trunk_top)
            cz.append(trunk_top + 0.9 * crown)
            cr.append(crown)
            tints.append(rng.uniform(0.75, 1.2, n))
    if not kinds:
        return PropSet.empty()
    cat = np.concatenate
    return PropSet.build(
        road, cat(kinds), cat(ss), cat(offs), cat(widths), cat(heights), cat(cz), cat(cr), cat(tints)
    )


class Scene:
    """One procedural driving scene, deterministic by ``seed``.

    Frame index = time step (``t = index / fps``); valid frames are ``0 .. num_frames - 1``.
    Poses follow Epona: x forward [m], y left [m], yaw [deg, left positive].

    Parts (public attributes): ``road`` (:class:`Road`), ``speed_profile``, ``trajectory``
    (:class:`Trajectory`, world poses of every step), ``props`` (:class:`PropSet`), ``camera``
    (:class:`Camera`) and ``renderer`` (:class:`Renderer`). Rendered frames are cached (the last
    ``cache_frames`` of them)."""

    def __init__(
        self,
        seed: int,
        image_size: Tuple[int, int] = (64, 128),
        fps: float = 5,
        config: Optional[SceneConfig] = None,
        scenario: Optional[str] = None,
        cache_frames: int = 256,
    ) -> None:
        self.seed = int(seed)
        self.scenario = scenario
        self.config = cfg = config or SceneConfig()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.fps = float(fps)
        if self.fps <= 0:
            raise ValueError("fps must be positive")
        if cfg.num_frames < 1:
            raise ValueError("num_frames must be >= 1")
        streams = dict(zip(_STREAMS, np.random.SeedSequence(self.seed).spawn(len(_STREAMS))))
        rng = {k: np.random.default_rng(v) for k, v in streams.items()}

        self.speed_profile = _make_speed(cfg, rng["speed"], cfg.num_frames / self.fps)
        travel = float(self.speed_profile.distance(np.array(cfg.num_frames / self.fps)))
        view = 450.0  # road needed ahead of the last frame (render range and props)
        needed = 1.1 * travel + view
        lane_width = _u(rng["road"], cfg.lane_width)
        dash_phase = _u(rng["road"], (0.0, 9.0))
        curvature = _make_curvature(cfg, rng["road"], needed)
        self.road = Road(
            curvature, length=needed, lane_width=lane_width, num_lanes=cfg.num_lanes, dash_phase=dash_phase
        )
        base = Trajectory(
            self.road, self.speed_profile, lane=cfg.ego_lane, fps=self.fps, num_frames=cfg.num_frames
        )
        self.lane_changes = _make_lane_changes(cfg, rng["events"], self.road, base)
        if self.lane_changes:
            self.trajectory = Trajectory(
                self.road, self.speed_profile, lane=cfg.ego_lane, fps=self.fps, num_frames=cfg.num_frames,
                lane_changes=self.lane_changes,
            )
        else:
            self.trajectory = base
        self.traffic = _make_traffic(cfg, rng["traffic"], self.road, self.trajectory)
        self.props = _make_props(cfg, rng["props"], self.road, s_max=needed)
        self.camera = Camera(image_size=self.image_size)
        self.palette = make_palette(rng["lighting"], cfg.lighting)
        self.renderer = Renderer(
            self.camera, palette=self.palette, sky=SkyParams.random(rng["sky"]), fog_distance=self.palette.fog_distance
        )
        self._cache: Dict[int, np.ndarray] = {}
        self._cache_size = int(cache_frames)

    @classmethod
    def from_scenario(
        cls, name: str, seed: int, image_size: Tuple[int, int] = (64, 128), fps: float = 5, **overrides: Any
    ) -> "Scene":
        """A scene of the preset ``name`` (see :data:`SCENARIOS`); ``overrides`` are
        :class:`SceneConfig` fields (e.g. ``num_frames=200``)."""
        cfg = scenario_config(name).with_overrides(**overrides)
        return cls(seed, image_size=image_size, fps=fps, config=cfg, scenario=name)

    # -- indexing --------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return self.config.num_frames

    def __len__(self) -> int:
        return self.num_frames

    def _check(self, start: int, count: int, what: str = "frames") -> None:
        if count < 0 or start < 0 or start + count > self.num_frames:
            raise IndexError(f"{what} [{start}, {start + count}) out of range [0, {self.num_frames})")

    # -- frames ----------------------------------------------------------------------------------
    def render(self, index: int, traffic: bool = True) -> np.ndarray:
        """Frame ``index`` as ``uint8 [H, W, 3]`` (``traffic=False``: without the other vehicles,
        not cached)."""
        self._check(index, 1)
        pose, s = self.trajectory.pose(index), float(self.trajectory.arc_length(index))
        if not traffic:
            return self.renderer.render(pose, self.road, self.props, s_hint=s)
        hit = self._cache.get(index)
        if hit is not None:
            return hit.copy()
        img = self.renderer.render(pose, self.road, self.props, s_hint=s, vehicles=self._boxes(index))
        if self._cache_size > 0:
            if len(self._cache) >= self._cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[index] = img
            return img.copy()
        return img

    def _boxes(self, index: int) -> Optional[np.ndarray]:
        return self.traffic.render_boxes(index) if len(self.traffic) else None

    def render_pose(self, world_pose: np.ndarray, index: Optional[int] = None) -> np.ndarray:
        """The view from an arbitrary world pose (x, y, yaw [deg]), e.g. where a closed-loop ego
        driven by predicted poses ended up; with ``index``, the other vehicles are drawn where they
        are at that time step (without it, none are drawn); not cached."""
        vehicles = None
        if index is not None:
            self._check(int(index), 1)
            vehicles = self._boxes(int(index))
        return self.renderer.render(np.asarray(world_pose, dtype=np.float64), self.road, self.props, vehicles=vehicles)

    def road_coordinates(self, world_pose: np.ndarray) -> tuple[float, float, float]:
        """``(s, lateral offset from the centre of the nearest lane [m, left +], heading error
        [deg])`` of a world pose: what a lane-keeping score needs."""
        p = np.asarray(world_pose, dtype=np.float64)
        s, lat, head = self.road.project(p[0:1], p[1:2])
        err = (p[2] - math.degrees(float(head[0])) + 180.0) % 360.0 - 180.0
        centres = np.array([self.road.lane_center(j) for j in range(self.road.num_lanes)])
        near = centres[int(np.argmin(np.abs(centres - float(lat[0]))))]
        return float(s[0]), float(lat[0]) - float(near), float(err)

    # -- traffic ---------------------------------------------------------------------------------
    def vehicle_states(self, index: int) -> np.ndarray:
        """World-frame states of the other vehicles at time step ``index``: ``float64 [n, 6]``
        (x, y, yaw [deg], length, width, speed [m/s])."""
        self._check(index, 1)
        return self.traffic.world(index).copy()

    def vehicles(self, index: int) -> np.ndarray:
        """The other vehicles at time step ``index`` in the ego frame of frame ``index``:
        ``float64 [n, 5]`` (x, y, yaw [deg], length, width), box centres."""
        st = self.vehicle_states(index)
        out = st[:, :5].copy()
        out[:, :3] = relative(self.trajectory.pose(index), st[:, :3])
        return out

    def lateral_offset(self, index: int) -> float:
        """The ego's lateral offset from the road's reference line at time step ``index``."""
        return float(self.trajectory.offset_at(index))

    def frames(self, start: int, count: int) -> np.ndarray:
        """Frames ``start .. start + count - 1`` as ``uint8 [count, H, W, 3]``."""
        self._check(start, count)
        h, w = self.image_size
        out = np.empty((count, h, w, 3), dtype=np.uint8)
        for j in range(count):
            out[j] = self.render(start + j)
        return out

    # -- poses -----------------------------------------------------------------------------------
    def world_poses(self, start: int, count: int) -> np.ndarray:
        """World poses (float64 ``[count, 3]``) of time steps ``start .. start + count - 1``."""
        self._check(start, count)
        return self.trajectory.pose(np.arange(start, start + count))

    def delta_poses(self, start: int, count: int) -> np.ndarray:
        """``float32 [count, 3]``: for frames ``i = start .. start + count - 1``, the motion from
        frame ``i - 1`` to frame ``i`` in frame ``i - 1``'s coordinates (yaw in degrees)."""
        self._check(start, count, "delta poses")
        idx = np.arange(start, start + count)
        prev = self.trajectory.pose(idx - 1)
        cur = self.trajectory.pose(idx)
        return relative(prev, cur).astype(np.float32)

    def future_poses(self, index: int, horizon: int = 15) -> np.ndarray:
        """``float32 [horizon, 3]``: the poses of frames ``index + 1 .. index + horizon`` relative
        to frame ``index``."""
        self._check(index, horizon + 1, "future poses")
        base = self.trajectory.pose(index)
        fut = self.trajectory.pose(np.arange(index + 1, index + horizon + 1))
        return relative(base, fut).astype(np.float32)

    def context(self, index: int = 9, frames: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """The model context ending at frame ``index``: frames ``index - frames + 1 .. index``
        (``uint8 [frames, H, W, 3]``) and their delta poses (``float32 [frames, 3]``)."""
        start = index - frames + 1
        return self.frames(start, frames), self.delta_poses(start, frames)

    def speed(self, index: int) -> float:
        return float(self.trajectory.speed(index))

    def __repr__(self) -> str:
        name = self.scenario or "custom"
        return (
            f"Scene(seed={self.seed}, scenario={name!r}, frames={self.num_frames}, "
            f"image_size={self.image_size})"
        )


# ================================================================================================
# Writing a scene to disk
# ================================================================================================
@dataclass
class RenderedScene:
    """What :func:`render_scene` wrote."""

    pngs: list = field(default_factory=list)
    gif: Optional[Path] = None


def render_scene(
    seed: int,
    out_dir: str | Path,
    frames: int = 30,
    scenario: Optional[str] = None,
    start: int = 0,
    image_size: Tuple[int, int] = (64, 128),
    scale: int = 4,
    fps: float = 5,
) -> RenderedScene:
    """Render ``frames`` frames of a scene into ``out_dir``: the raw PNGs (``frame_000.png`` ...,
    at the render size) and an animated GIF ``scene.gif`` upscaled ``scale`` times."""
    from ..viz import save_frames_png, save_gif

    if scenario is None:
        scene = Scene(seed, image_size=image_size, fps=fps)
    else:
        scene = Scene.from_scenario(scenario, seed, image_size=image_size, fps=fps)
    imgs = scene.frames(start, frames)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pngs = save_frames_png(imgs, out, prefix="frame")
    gif = save_gif(imgs, out / "scene.gif", fps=fps, scale=scale)
    return RenderedScene(pngs=pngs, gif=gif)


def stacked_context(scenes: Sequence["Scene"], index: int | Sequence[int], frames: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The contexts of several scenes as one batch: ``(uint8 [B, frames, H, W, 3], float32 [B, frames, 3])``
    ending at frame ``index`` (one index for all, or one per scene)."""
    idx = [index] * len(scenes) if isinstance(index, (int, np.integer)) else list(index)
    ctx = [sc.context(index=int(i), frames=frames) for sc, i in zip(scenes, idx)]
    return np.stack([f for f, _ in ctx]), np.stack([p for _, p in ctx])
