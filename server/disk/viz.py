"""A world scene written to files (:func:`render_scene`: its frames as PNGs and an animated GIF).
The other output writers (frames, videos, skip-pattern figures, trajectory plots, overlays) are the
client's, :mod:`disk_client.viz`, so that ``disk-client rollout`` writes the same files as
``disk rollout`` without the server."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from disk_client.viz import save_frames_png, save_gif

from .world import Scene


# -- a world scene to files -----------------------------------------------------------------------
@dataclass
class RenderedScene:
    """What :func:`render_scene` wrote."""

    pngs: list = field(default_factory=list)
    gif: Path | None = None


def render_scene(
    seed: int,
    out_dir: str | Path,
    frames: int = 30,
    scenario: str | None = None,
    start: int = 0,
    image_size: tuple[int, int] = (64, 128),
    scale: int = 4,
    fps: float = 5,
) -> RenderedScene:
    """Render ``frames`` frames of a world scene into ``out_dir``: the raw PNGs (``frame_000.png`` ...,
    at the render size) and an animated GIF ``scene.gif`` upscaled ``scale`` times."""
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
