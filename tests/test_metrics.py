"""Metrics on cases with known answers."""

import numpy as np
import pytest

from disk.evaluation.metrics import RandomConvFeatures, frechet_distance, l2_at_horizons, psnr, ssim


def test_l2_at_horizons():
    truth = np.zeros((2, 15, 3))
    pred = np.zeros((2, 15, 3))
    pred[0, 4, :2] = (3.0, 4.0)  # 1 s: 5 m
    pred[1, 14, 1] = -2.0  # 3 s: 2 m
    pred[:, :, 2] = 30.0  # yaw does not count
    out = l2_at_horizons(pred, truth)
    assert out["1s"].tolist() == [5.0, 0.0] and out["3s"].tolist() == [0.0, 2.0] and out["2s"].tolist() == [0.0, 0.0]


def test_psnr_known_values():
    a = np.zeros((4, 8, 8, 3), np.uint8)
    assert psnr(a, a) == float("inf")
    b = a + 10
    assert psnr(a, b) == pytest.approx(10 * np.log10(255**2 / 100))


def test_ssim_identical_and_degraded():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (2, 32, 32, 3)).astype(np.uint8)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-9)
    noisy = np.clip(a + rng.normal(0, 40, a.shape), 0, 255)
    assert 0 < ssim(a, noisy) < 0.9
    assert ssim(a, 255 - a) < 0  # anti-correlated


def test_frechet_distance_known_answers():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, 3))
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-8)
    # same covariance, mean shifted by (1, 2, 0): FD = |dmu|^2 = 5 (up to sampling noise)
    y = rng.normal(size=(4000, 3)) + np.array([1.0, 2.0, 0.0])
    assert frechet_distance(x, y) == pytest.approx(5.0, abs=0.25)
    # N(0, I) vs N(0, 4I) in d dims: tr(I + 4I - 2*2I) = d
    z = rng.normal(size=(4000, 3)) * 2
    assert frechet_distance(x, z) == pytest.approx(3.0, abs=0.4)


def test_random_features_are_fixed_and_discriminative():
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (3, 64, 128, 3)).astype(np.uint8)
    f1, f2 = RandomConvFeatures(0)(frames), RandomConvFeatures(0)(frames)
    assert f1.shape == (3, 256) and np.array_equal(f1, f2)
    assert not np.array_equal(f1, RandomConvFeatures(1)(frames))
