"""Percentile bootstrap confidence intervals over evaluation units, and Pareto fronts.

An evaluation figure is a statistic of per-unit values (a unit is a validation scene or an
open-loop window): a mean, the PSNR of a mean squared error, a ratio of two means. Its confidence
interval resamples the units with replacement and recomputes the statistic (Efron's percentile
bootstrap). Where two policies ran on the same units with the same noise, their difference is
bootstrapped *paired*: the same resampled units for both, so the shared noise cancels.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

LEVEL = 0.95
RESAMPLES = 2000


@dataclass(frozen=True)
class Estimate:
    """A figure and its bootstrap confidence interval ``[lo, hi]`` at ``level``."""

    value: float
    lo: float
    hi: float
    level: float = LEVEL
    n: int = 0  # units

    def excludes(self, x: float = 0.0) -> bool:
        """Whether ``x`` lies outside the interval (a difference against ``x`` is significant)."""
        return not (self.lo <= x <= self.hi)

    def fmt(self, nd: int = 2, unit: str = "") -> str:
        def f(v):
            return "inf" if v == math.inf else ("-inf" if v == -math.inf else f"{v:.{nd}f}")

        return f"{f(self.value)}{unit} [{f(self.lo)}, {f(self.hi)}]"

    def as_dict(self) -> dict:
        return {"value": self.value, "lo": self.lo, "hi": self.hi, "level": self.level, "n": self.n}


def bootstrap(
    stat: Callable[..., float],
    *arrays: ArrayLike,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """``stat(*arrays)`` and its percentile bootstrap interval, resampling the units (the first axis,
    shared by all ``arrays``) with replacement; the same resampled units go to every array, which
    makes a statistic of two policies' values (a difference) a paired one."""
    arrs = [np.asarray(a, dtype=np.float64) for a in arrays]
    if not arrs:
        raise ValueError("bootstrap needs at least one array")
    n = len(arrs[0])
    if n < 1 or any(len(a) != n for a in arrs):
        raise ValueError(f"bootstrap: the arrays need the same number (>= 1) of units, got {[len(a) for a in arrs]}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    value = float(stat(*arrs))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(resamples, n))
    return _percentile_interval(value, [stat(*(a[i] for a in arrs)) for i in idx], level, n)


def _percentile_interval(value: float, replicates: list, level: float, n: int) -> Estimate:
    """The percentile interval of a statistic's bootstrap replicates (NaN replicates dropped)."""
    reps = np.asarray(replicates, dtype=np.float64)
    reps = reps[~np.isnan(reps)]
    if reps.size == 0:
        return Estimate(value, math.nan, math.nan, level, n)
    q = (1 - level) / 2
    lo, hi = np.quantile(reps, [q, 1 - q])
    return Estimate(value, float(lo), float(hi), level, n)


def unpaired_bootstrap(
    stat: Callable[[np.ndarray, np.ndarray], float],
    a: ArrayLike,
    b: ArrayLike,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Estimate:
    """``stat(a, b)`` of two independent samples (units of two runs that share nothing, e.g. the
    streams of two load-test cells) and its percentile bootstrap interval: each sample resampled
    with replacement on its own. ``n`` is the smaller sample's size."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(x) < 1 or len(y) < 1:
        raise ValueError(f"unpaired_bootstrap needs >= 1 unit in each sample, got {len(x)} and {len(y)}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    value = float(stat(x, y))
    rng = np.random.default_rng(seed)
    ix = rng.integers(0, len(x), size=(resamples, len(x)))
    iy = rng.integers(0, len(y), size=(resamples, len(y)))
    return _percentile_interval(value, [stat(x[i], y[j]) for i, j in zip(ix, iy)], level, min(len(x), len(y)))


def mean_ci(values: ArrayLike, **kw) -> Estimate:
    """The mean of per-unit values, with its interval."""
    return bootstrap(np.mean, values, **kw)


def paired_diff_ci(a: ArrayLike, b: ArrayLike, **kw) -> Estimate:
    """``mean(a) - mean(b)`` of two policies measured on the same units, paired."""
    return bootstrap(lambda x, y: float(np.mean(x) - np.mean(y)), a, b, **kw)


def ratio_ci(a: ArrayLike, b: ArrayLike, **kw) -> Estimate:
    """``mean(a) / mean(b)`` on the same units, paired."""
    return bootstrap(lambda x, y: float(np.mean(x) / np.mean(y)), a, b, **kw)


def psnr_of_mse(mse, peak: float = 255.0) -> float:
    """PSNR [dB] of the mean of per-unit mean squared errors."""
    m = float(np.mean(mse))
    return math.inf if m == 0 else 10.0 * math.log10(peak * peak / m)


def psnr_ci(mse: ArrayLike, **kw) -> Estimate:
    """PSNR of the pooled MSE of per-unit MSEs, with its interval."""
    return bootstrap(psnr_of_mse, mse, **kw)


def psnr_diff_ci(mse_a: ArrayLike, mse_b: ArrayLike, **kw) -> Estimate:
    """``PSNR(a) - PSNR(b)`` [dB] on the same units, paired."""
    return bootstrap(lambda x, y: psnr_of_mse(x) - psnr_of_mse(y), mse_a, mse_b, **kw)


def pareto_front(cost: Sequence[float], quality: Sequence[float], higher_is_better: bool = True) -> list[bool]:
    """Which points lie on the front of (low cost, good quality): point j is on it unless another
    point costs no more, is no worse, and is strictly better in one of the two."""
    c = np.asarray(cost, dtype=np.float64)
    q = np.asarray(quality, dtype=np.float64) * (1.0 if higher_is_better else -1.0)
    out = []
    for j in range(len(c)):
        dominated = (c <= c[j]) & (q >= q[j]) & ((c < c[j]) | (q > q[j]))
        out.append(not bool(dominated.any()))
    return out
