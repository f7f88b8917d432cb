"""Build the gateway for the configured backend and run it with uvicorn (``disk serve``)."""

from __future__ import annotations

from typing import Optional

from ..settings import Settings, get_settings
from .app import create_app
from .backends import Backend, EmbeddedBackend, TritonBackend


def build_backend(settings: Settings) -> tuple[Backend, tuple[int, int], int]:
    """The backend, and the frame size and context length its model expects."""
    from ..models import load_world_model

    loaded = load_world_model(settings.model if settings.model != "epona" else "tiny", settings.checkpoint, settings.device)
    model = loaded.model
    if settings.resolved_backend == "triton":
        backend: Backend = TritonBackend(settings.triton_url_list)
    else:
        from ..service import RolloutService

        backend = EmbeddedBackend(RolloutService(model, settings=settings))
    return backend, model.codec.image_size, model.context_frames


def build_app(settings: Optional[Settings] = None):
    settings = settings or get_settings()
    backend, size, t = build_backend(settings)
    return create_app(backend, settings, image_size=size, context_frames=t)


def serve(settings: Optional[Settings] = None) -> None:
    import uvicorn

    settings = settings or get_settings()
    uvicorn.run(build_app(settings), host=settings.host, port=settings.port, log_level="info")
