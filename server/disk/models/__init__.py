"""Models: MST, VisDiT, TrajDiT (``neural``), the frame codec, and the analytic backend."""

from .base import Cond, FrameCodec, WorldModel, gather_cond
from .registry import MODEL_NAMES, ROLLOUT_MODELS, LoadedModel, load_world_model

__all__ = [
    "Cond",
    "FrameCodec",
    "LoadedModel",
    "MODEL_NAMES",
    "ROLLOUT_MODELS",
    "WorldModel",
    "gather_cond",
    "load_world_model",
]
