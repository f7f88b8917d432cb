import pytest
import torch

from disk.models.analytic import AnalyticWorldModel


def synthetic_context(model, batch=1, seed=0, speed=1.6):
    """A deterministic context for tests: smooth random frames and steady forward motion."""
    g = torch.Generator().manual_seed(seed)
    h, w = model.codec.image_size
    t = model.context_frames
    low = torch.rand(batch, t, 3, h // 8, w // 8, generator=g)
    frames = torch.nn.functional.interpolate(low.reshape(batch * t, 3, h // 8, w // 8), size=(h, w), mode="bilinear")
    frames = (frames.reshape(batch, t, 3, h, w).permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8)
    poses = torch.zeros(batch, t, 3)
    poses[..., 0] = speed + 0.1 * torch.arange(batch).reshape(batch, 1)
    poses[..., 2] = 0.5 * torch.randn(batch, t, generator=g)
    return frames, poses


@pytest.fixture(scope="session")
def analytic():
    return AnalyticWorldModel()
