"""The front camera (pinhole, on the ego; declared in the client's distribution,
:mod:`disk_client.camera`, whose figures use it too), the colour palettes of the lighting presets
and the sky's clouds."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from disk_client.camera import Camera as Camera  # re-exported: the pinhole model, shared with the client

from .config import Color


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

    def scaled(self, k: float, tint: Color = (1.0, 1.0, 1.0)) -> Palette:
        """All colours times ``k * tint`` (a per-scene exposure and white-balance jitter)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                out[f.name] = tuple(float(min(c * k * t, 1.0)) for c, t in zip(v, tint))
        return replace(self, **out)


# Lighting presets (the scene draws one per seed from its lighting stream, see ``LIGHTING_WEIGHTS``).
PALETTES: dict[str, Palette] = {
    "day": Palette(),
    "bright": Palette(
        sky_zenith=(0.16, 0.40, 0.86),
        sky_horizon=(0.62, 0.78, 0.95),
        grass=(0.33, 0.55, 0.19),
        grass_alt=(0.45, 0.60, 0.22),
        asphalt=(0.31, 0.31, 0.33),
        fog=(0.66, 0.79, 0.94),
        vehicle_light=1.05,
        fog_distance=190.0,
        name="bright",
    ),
    "overcast": Palette(
        sky_zenith=(0.54, 0.57, 0.62),
        sky_horizon=(0.77, 0.79, 0.81),
        cloud=(0.66, 0.68, 0.71),
        grass=(0.27, 0.40, 0.21),
        grass_alt=(0.34, 0.44, 0.23),
        shoulder=(0.45, 0.43, 0.38),
        asphalt=(0.29, 0.29, 0.30),
        marking=(0.82, 0.82, 0.80),
        post=(0.80, 0.80, 0.78),
        foliage=(0.14, 0.30, 0.13),
        fog=(0.75, 0.77, 0.79),
        shadow=(0.16, 0.16, 0.17),
        vehicle_light=0.85,
        fog_distance=100.0,
        name="overcast",
    ),
    "dusk": Palette(
        sky_zenith=(0.18, 0.22, 0.44),
        sky_horizon=(0.93, 0.58, 0.34),
        cloud=(0.80, 0.50, 0.42),
        grass=(0.19, 0.29, 0.13),
        grass_alt=(0.25, 0.32, 0.14),
        shoulder=(0.36, 0.31, 0.26),
        asphalt=(0.19, 0.18, 0.20),
        marking=(0.78, 0.72, 0.62),
        post=(0.78, 0.72, 0.64),
        post_band=(0.80, 0.28, 0.10),
        trunk=(0.24, 0.16, 0.10),
        foliage=(0.10, 0.22, 0.10),
        fog=(0.70, 0.50, 0.38),
        shadow=(0.05, 0.04, 0.05),
        tail_light=(1.0, 0.18, 0.10),
        vehicle_light=0.65,
        fog_distance=120.0,
        name="dusk",
    ),
    "haze": Palette(
        sky_zenith=(0.52, 0.60, 0.72),
        sky_horizon=(0.84, 0.84, 0.81),
        cloud=(0.90, 0.90, 0.88),
        grass=(0.33, 0.46, 0.25),
        grass_alt=(0.42, 0.50, 0.27),
        asphalt=(0.32, 0.32, 0.33),
        fog=(0.84, 0.84, 0.81),
        shadow=(0.18, 0.18, 0.19),
        vehicle_light=0.95,
        fog_distance=70.0,
        name="haze",
    ),
}
LIGHTING_WEIGHTS: dict[str, float] = {"day": 0.35, "bright": 0.15, "overcast": 0.25, "dusk": 0.12, "haze": 0.13}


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

    az: tuple[float, ...] = ()
    el: tuple[float, ...] = ()
    width: tuple[float, ...] = ()
    height: tuple[float, ...] = ()
    opacity: float = 0.8

    @classmethod
    def random(cls, rng: np.random.Generator, clouds: int | None = None) -> SkyParams:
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
