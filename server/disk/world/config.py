"""The scene generator's parameters (:class:`SceneConfig`) and the named presets (:data:`SCENARIOS`)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

Color = tuple[float, float, float]
Range = tuple[float, float]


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
    vehicles: tuple[int, int] = (0, 4)  # number of other vehicles (inclusive range)
    lane_change_prob: float = 0.5
    lane_change_first: Range = (3.0, 15.0)
    lane_change_duration: Range = (3.0, 4.5)
    lane_change_gap: Range = (8.0, 25.0)
    lighting: str = "random"  # "random" or a key of PALETTES

    def with_overrides(self, **overrides: Any) -> SceneConfig:
        names = {f.name for f in fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown scene parameters {bad}; valid: {sorted(names)}")
        return replace(self, **overrides)


SCENARIOS: dict[str, dict[str, Any]] = {
    "random": {},
    "straight": {"layout": "straight"},
    "left_curve": {"layout": "left", "curve_length": (220.0, 320.0), "curve_radius": (90.0, 200.0)},
    "right_curve": {"layout": "right", "curve_length": (220.0, 320.0), "curve_radius": (90.0, 200.0)},
    "s_curve": {"layout": "s", "curve_length": (70.0, 120.0), "curve_radius": (90.0, 180.0)},
    "braking": {"layout": "straight", "speed_mode": "brake", "speed": (11.0, 15.0), "lane_change_prob": 0.0},
    "lane_change": {"lane_change_prob": 1.0, "lane_change_first": (2.0, 4.0), "lane_change_gap": (6.0, 12.0)},
    "traffic": {"vehicles": (3, 4)},
}


def scenario_config(name: str) -> SceneConfig:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(sorted(SCENARIOS))}")
    return SceneConfig().with_overrides(**SCENARIOS[name])


def sample_range(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])
