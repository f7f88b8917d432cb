"""SE(2) pose algebra of the world (declared in the client's distribution, :mod:`disk_client.geometry`,
which the figures of ``disk-client rollout`` use too); re-exported here for the world's modules."""

from disk_client.geometry import (
    box_corners,
    boxes_overlap,
    compose,
    deltas_from_relative,
    integrate_deltas,
    inverse,
    relative,
    transform_points,
    wrap_degrees,
)

__all__ = [
    "wrap_degrees",
    "compose",
    "inverse",
    "relative",
    "transform_points",
    "integrate_deltas",
    "deltas_from_relative",
    "box_corners",
    "boxes_overlap",
]
