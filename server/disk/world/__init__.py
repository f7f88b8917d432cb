"""The synthetic driving world that provides contexts: a procedural road (:mod:`.road`), the ego motion
on it (:mod:`.motion`), other vehicles (:mod:`.traffic`), a pinhole front camera and its palettes
(:mod:`.camera`), a vectorised renderer (:mod:`.render`), the scene generator and its presets
(:mod:`.config`, :mod:`.scene`), the seed splits (:mod:`.splits`), model contexts from scenes
(:mod:`.contexts`); its SE(2) pose algebra, in Epona's convention, is :mod:`disk_client.geometry`.

Everything is deterministic by an integer seed. The seed is split (``numpy.random.SeedSequence``)
into independent named streams, one per component (road, speed, props, sky, ...), so that a
component added later draws from its own stream and leaves the existing scenes unchanged.

Coordinates: world frame = the ego frame of time step 0 at ``s = 0`` of the road's reference line,
``x`` forward, ``y`` left, ``z`` up, yaw in degrees counter-clockwise (Epona's convention). The ego
drives on the right-hand lane (lane 0 is the rightmost) by default. Writing a scene's frames to files
is :func:`disk.viz.render_scene` (the world itself writes no files).
"""

from .camera import LIGHTING_WEIGHTS, PALETTES, Camera, Palette, SkyParams, make_palette
from .config import SCENARIOS, SceneConfig, scenario_config
from .contexts import make_scenes, scene_contexts, stacked_context
from .motion import LaneChange, SpeedProfile, SpeedTransition, Trajectory
from .render import Renderer
from .road import CurvatureProfile, CurveSegment, LaneMarking, PropSet, Road
from .scene import Scene
from .splits import SPLITS, split_of, split_seeds
from .traffic import EGO_LENGTH, EGO_WIDTH, Traffic, Vehicle

__all__ = [
    "EGO_LENGTH",
    "EGO_WIDTH",
    "LIGHTING_WEIGHTS",
    "PALETTES",
    "SCENARIOS",
    "SPLITS",
    "Camera",
    "CurvatureProfile",
    "CurveSegment",
    "LaneChange",
    "LaneMarking",
    "Palette",
    "PropSet",
    "Renderer",
    "Road",
    "Scene",
    "SceneConfig",
    "SkyParams",
    "SpeedProfile",
    "SpeedTransition",
    "Traffic",
    "Trajectory",
    "Vehicle",
    "make_palette",
    "make_scenes",
    "scenario_config",
    "scene_contexts",
    "split_of",
    "split_seeds",
    "stacked_context",
]
