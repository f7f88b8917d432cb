"""The bootstrap helper and the Pareto front, on inputs with known answers."""

import math

import numpy as np
import pytest

from disk.evaluation.stats import (
    bootstrap, mean_ci, paired_diff_ci, pareto_front, psnr_ci, psnr_diff_ci, psnr_of_mse, ratio_ci,
)


def test_mean_ci_covers_like_the_normal_interval():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, size=400)
    e = mean_ci(x)
    assert e.value == pytest.approx(x.mean()) and e.n == 400
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))  # the normal-theory half width
    assert e.lo < e.value < e.hi
    assert (e.hi - e.lo) / 2 == pytest.approx(half, rel=0.15)


def test_coverage_over_repeated_experiments():
    rng = np.random.default_rng(2)
    hits = sum(mean_ci(rng.exponential(1.0, size=60), resamples=400, seed=k).excludes(1.0) is False for k in range(200))
    assert 0.88 <= hits / 200 <= 0.99


def test_constant_values_give_a_point_interval_and_bad_input_is_refused():
    e = mean_ci([2.5] * 10)
    assert (e.value, e.lo, e.hi) == (2.5, 2.5, 2.5) and not e.excludes(2.5) and e.excludes(2.4)
    with pytest.raises(ValueError):
        bootstrap(np.mean, [1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        mean_ci([])
    with pytest.raises(ValueError):
        mean_ci([1.0], level=1.0)


def test_paired_difference_cancels_the_shared_noise():
    rng = np.random.default_rng(3)
    shared = rng.normal(0, 5.0, size=30)  # large noise common to both policies
    a = shared + 0.3 + rng.normal(0, 0.05, size=30)
    b = shared
    d = paired_diff_ci(a, b)
    assert d.value == pytest.approx(0.3, abs=0.05) and d.excludes(0.0) and d.hi - d.lo < 0.1
    # unpaired, the same difference is lost in the noise
    ua, ub = mean_ci(a), mean_ci(b)
    assert ua.lo < ub.hi
    exact = paired_diff_ci(b + 1.0, b)
    assert exact.lo == pytest.approx(1.0) and exact.hi == pytest.approx(1.0)


def test_psnr_and_ratio_statistics():
    mse = np.array([100.0, 100.0, 100.0])
    assert psnr_of_mse(mse) == pytest.approx(10 * math.log10(255**2 / 100))
    assert psnr_of_mse([0.0]) == math.inf
    e = psnr_ci(mse)
    assert e.lo == pytest.approx(e.value) == pytest.approx(e.hi)
    d = psnr_diff_ci(mse / 10, mse)  # ten times less error: +10 dB on every resample
    assert d.value == pytest.approx(10.0) and d.lo == pytest.approx(10.0)
    r = ratio_ci([2.0, 4.0, 6.0], [1.0, 2.0, 3.0])
    assert r.value == pytest.approx(2.0) and r.lo == pytest.approx(2.0) and r.hi == pytest.approx(2.0)


def test_pareto_front():
    cost = [10, 20, 30, 20, 40, 10]
    psnr = [20, 25, 24, 26, 30, 20]
    assert pareto_front(cost, psnr) == [True, False, False, True, True, True]
    # lower is better (an L2): the same points mirrored
    assert pareto_front(cost, [-q for q in psnr], higher_is_better=False) == [True, False, False, True, True, True]
    assert pareto_front([1], [1]) == [True]
