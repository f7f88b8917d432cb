"""Other vehicles: their motion along the road relative to the ego's speed profile, drawn per seed
without overlapping the ego or each other, and the ego's lane changes."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .config import Color, sample_range
from .motion import LaneChange, Trajectory
from .road import Road

if TYPE_CHECKING:
    from .config import SceneConfig


VEHICLE_COLORS: tuple[Color, ...] = (
    (0.70, 0.08, 0.07),
    (0.10, 0.22, 0.55),
    (0.86, 0.86, 0.84),
    (0.55, 0.57, 0.60),
    (0.09, 0.09, 0.10),
    (0.12, 0.32, 0.18),
    (0.85, 0.65, 0.10),
    (0.35, 0.20, 0.12),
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


def make_traffic(cfg: SceneConfig, rng: np.random.Generator, road: Road, traj: Trajectory) -> Traffic:
    lo, hi = int(cfg.vehicles[0]), int(cfg.vehicles[1])
    n = int(rng.integers(lo, hi + 1)) if hi > lo else lo
    accepted: list[Vehicle] = []
    tracks: list[tuple] = []
    ego: tuple = (traj.s, traj.offsets, EGO_LENGTH, EGO_WIDTH, traj.speeds)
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
                offset=road.lane_center(lane) + float(rng.uniform(-0.15, 0.15)),
                gap=gap,
                tau=tau,
                amp=amp,
                k=k,
                phase=float(rng.uniform(0, 2 * math.pi)),
                length=length,
                width=width,
                height=height,
                color=color,  # type: ignore[arg-type]
            )
            tr = Traffic(road, traj, [veh])
            track: tuple = (tr.s[:, 0], np.full(tr.s.shape[0], veh.offset), length, width, tr.states[:, 0, 5])
            if _conflicts(*ego, *track) or any(_conflicts(*t, *track) for t in tracks):
                continue
            accepted.append(veh)
            tracks.append(track)
            break
    return Traffic(road, traj, accepted)


def make_lane_changes(cfg: SceneConfig, rng: np.random.Generator, road: Road, traj: Trajectory) -> list:
    """Lane changes of one scene: with probability ``lane_change_prob`` a series of them (to the
    neighbouring lane and back), spaced ``lane_change_gap`` seconds apart, each only where the
    ego is fast enough (> 4 m/s) and the curve plus the lane change stay under 3.5 m/s^2 of lateral
    acceleration."""
    if road.num_lanes < 2 or rng.random() >= cfg.lane_change_prob:
        return []
    out = []
    lane = traj.lane
    horizon = traj.times[-1]
    t = sample_range(rng, cfg.lane_change_first)
    while t < horizon - 1.0:
        dur = max(sample_range(rng, cfg.lane_change_duration), math.sqrt(5.77 * road.lane_width / 2.0))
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
            t += dur + sample_range(rng, cfg.lane_change_gap)
        else:
            t += 2.0
    return out
