"""One procedural driving scene from a seed: road, ego motion, traffic, props, camera and renderer,
and the API the rollout uses (frames, delta poses, future poses, contexts)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from disk_client.geometry import relative

from .camera import Camera, SkyParams, make_palette
from .config import SceneConfig, sample_range, scenario_config
from .motion import SpeedProfile, SpeedTransition, Trajectory
from .render import Renderer
from .road import POST, TREE, CurvatureProfile, CurveSegment, PropSet, Road
from .traffic import make_lane_changes, make_traffic

# Independent random streams of one seed (append new ones at the end: never reorder).
_STREAMS = ("road", "speed", "props", "sky", "traffic", "lighting", "events", "spare")


def _make_speed(cfg: SceneConfig, rng: np.random.Generator, duration: float) -> SpeedProfile:
    v0 = sample_range(rng, cfg.speed)
    if cfg.speed_mode == "brake":
        t0 = sample_range(rng, cfg.brake_at)
        decel = sample_range(rng, cfg.brake_decel)
        return SpeedProfile(v0, [SpeedTransition(t0, 1.5 * v0 / decel, 0.0)])
    if cfg.speed_mode != "cruise":
        raise ValueError(f"unknown speed_mode {cfg.speed_mode!r}; valid: 'cruise', 'brake'")
    lo, hi = cfg.speed[0] - 2.0, cfg.speed[1] + 2.0
    transitions = []
    t, v = sample_range(rng, (2.0, 4.0)), v0
    while t < duration:
        target = float(np.clip(v + sample_range(rng, cfg.speed_change), max(lo, 1.0), hi))
        accel = sample_range(rng, (0.4, cfg.max_accel))
        # peak jerk of a smoothstep transition is 6 |dv| / T^2: keep it under 2 m/s^3
        dur = max(1.5 * abs(target - v) / accel, math.sqrt(3.0 * abs(target - v)), 0.5)
        transitions.append(SpeedTransition(t, dur, target))
        v = target
        t += dur + sample_range(rng, cfg.speed_hold)
    return SpeedProfile(v0, transitions)


def _make_curvature(cfg: SceneConfig, rng: np.random.Generator, needed: float) -> CurvatureProfile:
    first = sample_range(rng, cfg.first_curve_at)
    segs: list[CurveSegment] = []
    if cfg.layout == "straight":
        segs = [CurveSegment.straight(needed)]
    elif cfg.layout in ("left", "right"):
        segs = [
            CurveSegment.straight(first),
            CurveSegment.arc(
                sample_range(rng, cfg.curve_length), sample_range(rng, cfg.curve_radius), cfg.layout == "left"
            ),
        ]
    elif cfg.layout == "s":
        segs = [
            CurveSegment.straight(first),
            CurveSegment.arc(sample_range(rng, cfg.curve_length), sample_range(rng, cfg.curve_radius), True),
            CurveSegment.straight(sample_range(rng, (10.0, 30.0))),
            CurveSegment.arc(sample_range(rng, cfg.curve_length), sample_range(rng, cfg.curve_radius), False),
        ]
    elif cfg.layout == "random":
        segs = [CurveSegment.straight(first)]
        total = first
        while total < needed:
            length, radius = sample_range(rng, cfg.curve_length), sample_range(rng, cfg.curve_radius)
            seg = CurveSegment.arc(length, radius, left=bool(rng.random() < 0.5))
            segs.append(seg)
            segs.append(CurveSegment.straight(sample_range(rng, cfg.straight_length)))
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
        spacing = sample_range(rng, cfg.post_spacing)
        for side in (-1.0, 1.0):
            phase = sample_range(rng, (0.0, spacing))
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
    return PropSet.build(road, cat(kinds), cat(ss), cat(offs), cat(widths), cat(heights), cat(cz), cat(cr), cat(tints))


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
        image_size: tuple[int, int] = (64, 128),
        fps: float = 5,
        config: SceneConfig | None = None,
        scenario: str | None = None,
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
        lane_width = sample_range(rng["road"], cfg.lane_width)
        dash_phase = sample_range(rng["road"], (0.0, 9.0))
        curvature = _make_curvature(cfg, rng["road"], needed)
        self.road = Road(
            curvature, length=needed, lane_width=lane_width, num_lanes=cfg.num_lanes, dash_phase=dash_phase
        )
        base = Trajectory(self.road, self.speed_profile, lane=cfg.ego_lane, fps=self.fps, num_frames=cfg.num_frames)
        self.lane_changes = make_lane_changes(cfg, rng["events"], self.road, base)
        if self.lane_changes:
            self.trajectory = Trajectory(
                self.road,
                self.speed_profile,
                lane=cfg.ego_lane,
                fps=self.fps,
                num_frames=cfg.num_frames,
                lane_changes=self.lane_changes,
            )
        else:
            self.trajectory = base
        self.traffic = make_traffic(cfg, rng["traffic"], self.road, self.trajectory)
        self.props = _make_props(cfg, rng["props"], self.road, s_max=needed)
        self.camera = Camera(image_size=self.image_size)
        self.palette = make_palette(rng["lighting"], cfg.lighting)
        self.renderer = Renderer(
            self.camera, palette=self.palette, sky=SkyParams.random(rng["sky"]), fog_distance=self.palette.fog_distance
        )
        self._cache: dict[int, np.ndarray] = {}
        self._cache_size = int(cache_frames)

    @classmethod
    def from_scenario(
        cls, name: str, seed: int, image_size: tuple[int, int] = (64, 128), fps: float = 5, **overrides: Any
    ) -> Scene:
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

    def _boxes(self, index: int) -> np.ndarray | None:
        return self.traffic.render_boxes(index) if len(self.traffic) else None

    def render_pose(self, world_pose: np.ndarray, index: int | None = None) -> np.ndarray:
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
        return f"Scene(seed={self.seed}, scenario={name!r}, frames={self.num_frames}, image_size={self.image_size})"
