"""Quality metrics with known answers: L2 at horizons, PSNR, SSIM, and a Frechet distance.

The Frechet distance is computed in the feature space of :class:`RandomConvFeatures`: a fixed,
seeded, untrained convolutional network (Inception weights cannot be downloaded here). Random
convolutional features are a known stand-in for a learned extractor; the figure is comparable only
with itself (same extractor, same seed), never with published FID values.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

FPS = 5
HORIZONS_S = (1, 2, 3)


def l2_at_horizons(pred: np.ndarray, truth: np.ndarray, fps: int = FPS) -> dict[str, np.ndarray]:
    """Euclidean (x, y) error of predicted poses [n, T, 3] against the truth at 1 s, 2 s, 3 s
    (pose index fps * s - 1), per sample."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    out = {}
    for s in HORIZONS_S:
        i = fps * s - 1
        if i < pred.shape[1]:
            out[f"{s}s"] = np.linalg.norm(pred[:, i, :2] - truth[:, i, :2], axis=-1)
    return out


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB of two uint8 (or float) images or stacks."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def _gauss(size: int = 7, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    """Mean SSIM (Wang et al. 2004; 7x7 Gaussian window, sigma 1.5, K1 = 0.01, K2 = 0.03) over the
    channels of images [..., H, W, 3]."""
    x = torch.as_tensor(np.asarray(a, np.float64)).reshape(-1, *np.shape(a)[-3:]).permute(0, 3, 1, 2)
    y = torch.as_tensor(np.asarray(b, np.float64)).reshape(-1, *np.shape(b)[-3:]).permute(0, 3, 1, 2)
    c = x.shape[1]
    w = _gauss().repeat(c, 1, 1, 1)
    c1, c2 = (0.01 * peak) ** 2, (0.03 * peak) ** 2

    def blur(z):
        return F.conv2d(z, w, groups=c)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())


class RandomConvFeatures:
    """A fixed random CNN (seeded, untrained): 3 strided conv layers with ReLU, global average and
    max pooling -> a 256-d feature per frame."""

    def __init__(self, seed: int = 0, width: int = 64):
        g = torch.Generator().manual_seed(seed)
        chans = [3, width, 2 * width, 2 * width]
        self.weights = []
        for cin, cout in zip(chans, chans[1:]):
            w = torch.randn(cout, cin, 3, 3, generator=g) * (2.0 / (cin * 9)) ** 0.5
            self.weights.append(w)

    @torch.no_grad()
    def __call__(self, frames: np.ndarray) -> np.ndarray:
        x = (
            torch.as_tensor(np.asarray(frames)).float().reshape(-1, *np.shape(frames)[-3:]).permute(0, 3, 1, 2) / 127.5
            - 1
        )
        for w in self.weights:
            x = F.relu(F.conv2d(x, w, stride=2, padding=1))
        return torch.cat((x.mean((2, 3)), x.amax((2, 3))), dim=1).numpy().astype(np.float64)


def _sqrtm_psd(m: np.ndarray) -> np.ndarray:
    vals, vecs = np.linalg.eigh((m + m.T) / 2)
    return (vecs * np.sqrt(np.clip(vals, 0, None))) @ vecs.T


def frechet_distance(fa: np.ndarray, fb: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to two feature sets [n, d]:
    ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a^1/2 S_b S_a^1/2)^1/2)``."""
    fa, fb = np.asarray(fa, np.float64), np.asarray(fb, np.float64)
    mu_a, mu_b = fa.mean(0), fb.mean(0)
    sa = np.cov(fa, rowvar=False) if len(fa) > 1 else np.zeros((fa.shape[1],) * 2)
    sb = np.cov(fb, rowvar=False) if len(fb) > 1 else np.zeros((fb.shape[1],) * 2)
    ra = _sqrtm_psd(sa)
    cross = _sqrtm_psd(ra @ sb @ ra)
    return float(np.sum((mu_a - mu_b) ** 2) + np.trace(sa) + np.trace(sb) - 2 * np.trace(cross))
