"""Model contexts from world scenes: the one place that turns seeds (and a scenario) into scenes and
their stacked context windows, for the rollout command, the service, the evaluation and the bench."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .scene import Scene


def make_scenes(
    seeds: Sequence[int], image_size: tuple[int, int] = (64, 128), scenario: str | None = None
) -> list[Scene]:
    """One scene per seed, of the preset ``scenario`` (``None``: the default random generator).
    An unknown scenario raises ``ValueError`` naming the valid ones."""
    if scenario:
        return [Scene.from_scenario(scenario, int(s), image_size=image_size) for s in seeds]
    return [Scene(int(s), image_size=image_size) for s in seeds]


def stacked_context(
    scenes: Sequence[Scene], index: int | Sequence[int], frames: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """The contexts of several scenes as one batch: ``(uint8 [B, frames, H, W, 3], float32 [B, frames, 3])``
    ending at frame ``index`` (one index for all, or one per scene)."""
    idx = [index] * len(scenes) if isinstance(index, (int, np.integer)) else list(index)
    ctx = [sc.context(index=int(i), frames=frames) for sc, i in zip(scenes, idx)]
    return np.stack([f for f, _ in ctx]), np.stack([p for _, p in ctx])


def scene_contexts(
    seeds: Sequence[int],
    image_size: tuple[int, int] = (64, 128),
    frames: int = 10,
    scenario: str | None = None,
    index: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The stacked contexts of the scenes of ``seeds`` (see :func:`make_scenes`): ``frames`` frames
    ending at frame ``index`` (default ``frames - 1``, the first full window)."""
    scenes = make_scenes(seeds, image_size=image_size, scenario=scenario)
    return stacked_context(scenes, frames - 1 if index is None else index, frames)
