"""Ego motion: a smooth speed profile over time and the ego trajectory on its lane of the road
(with optional lane changes), tabulated at ``fps``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .road import Road, smoothstep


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
            v = v + dv * smoothstep((t - tr.start) / tr.duration)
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
            raise IndexError(f"time step out of range [{self.first_index}, {self.num_frames - 1}]: {index}")
        return idx

    def pose(self, index: np.ndarray | int) -> np.ndarray:
        """World pose(s) of time step(s) ``index`` (float64)."""
        return self.world_poses[self._row(index)]

    def arc_length(self, index: np.ndarray | int) -> np.ndarray:
        return self.s[self._row(index)]

    def speed(self, index: np.ndarray | int) -> np.ndarray:
        return self.speeds[self._row(index)]
