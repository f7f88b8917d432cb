"""Step policies: the rule that decides, per sample and diffusion step, whether a branch evaluates
its network (compute) or forms the step's velocity from what it computed before (skip).

A policy is a rule object kept apart from its state (the way diffusers keeps a hook's config apart
from its state): :meth:`StepPolicy.start` makes the per-sample state of one branch and rollout step,
:meth:`StepPolicy.own` gives the decisions of diffusion step ``i`` and :meth:`StepPolicy.computed`
hears what the computed samples' fresh velocities said. The bookkeeping every policy shares (the
decisions, DISK's flags and diffs, the consecutive-skip counters, the velocity history of the reuse
rule) lives in :class:`~disk.orchestration.controller.BranchController`, which owns the state and
hands it to the rule.

Each rule reads one *signal* per step at most, recorded in the trace so that ``disk replay`` can
recheck its decisions: ``teacache``: the relative L1 change of the first block's timestep-modulated
input since the previous step (a probe: a fraction of an evaluation, at every step); ``first_block``:
the relative L1 change of the first block's residual since the last computed step (the first block
runs at every step); ``error_control``: at a computed step, the relative L1 error of what the reuse
rule would have given there against the fresh velocity (no extra evaluation). ``disk`` reads its
diffs (the contract's ``d_i``), ``none``, ``uniform``, ``fixed`` and ``magcache`` read nothing at
run time (``fixed`` and ``magcache`` read their calibration once).

The policies beside DISK never let the gate force computes: the gate is DISK's (its sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from disk_client.protocol import DiskConfig

if TYPE_CHECKING:
    from .calibration import BranchCalibration
    from .controller import BranchController


@dataclass(frozen=True)
class PolicyDefaults:
    """A policy's own values of the settings a request leaves out (``None`` in :class:`DiskConfig`).

    Chosen on the tiny model at about DISK's default cost (28-30 evaluations of K = 100 per branch);
    ``budget`` and ``keep_*`` scale with K (they are given for K = 100 and rounded)."""

    threshold: float | None = None
    max_run: int | None = None
    keep_first: int = 1
    keep_last: int = 0
    budget: int | None = None  # of K = 100


DEFAULTS: dict[str, PolicyDefaults] = {
    "fixed": PolicyDefaults(keep_first=2, keep_last=3, budget=30),
    "teacache": PolicyDefaults(threshold=0.05, max_run=8, keep_first=2, keep_last=1),
    "magcache": PolicyDefaults(threshold=0.06, max_run=4, keep_first=2, keep_last=1),
    "first_block": PolicyDefaults(threshold=0.08, max_run=8, keep_first=2, keep_last=1),
    "error_control": PolicyDefaults(threshold=0.03, max_run=24, keep_first=2, keep_last=3),
}


def _scaled(n: int, k: int) -> int:
    return max(0, min(k, round(n * k / 100)))


@dataclass(frozen=True)
class Resolved:
    """The settings of a policy for one K: the request's where given, else the policy's defaults."""

    threshold: float | None
    max_run: int
    keep_first: int
    keep_last: int
    budget: int | None


def resolve(config: DiskConfig) -> Resolved:
    k = config.diffusion_steps
    d = DEFAULTS.get(config.policy, PolicyDefaults())
    first = config.keep_first if config.keep_first is not None else min(k, max(1, _scaled(d.keep_first, k)))
    last = config.keep_last if config.keep_last is not None else min(k - first, _scaled(d.keep_last, k))
    budget = config.budget
    if budget is None and d.budget is not None and config.policy == "fixed":
        budget = max(first + last, min(k, _scaled(d.budget, k)))
    if budget is not None:  # the policy's own keep defaults fit a small budget (a request's are validated)
        if config.keep_first is None:
            first = min(first, budget)
        if config.keep_last is None:
            last = min(last, budget - first)
    max_run = config.max_run if config.max_run is not None else (d.max_run if d.max_run is not None else k)
    threshold = config.threshold if config.threshold is not None else d.threshold
    return Resolved(threshold, max_run, first, last, budget)


class StepPolicy:
    """The rule of one policy (see the module docstring). ``probe`` names the partial call the
    sampler makes at every step before deciding: ``None``, ``"probe"`` (the first block's modulated
    input) or ``"head"`` (the first block)."""

    name = ""
    probe: str | None = None

    def __init__(self, config: DiskConfig) -> None:
        self.config = config
        self.k = config.diffusion_steps
        self.settings = resolve(config)

    def start(self, ctrl: BranchController) -> Any:
        return None

    def own(self, ctrl: BranchController, i: int, signal: np.ndarray | None) -> np.ndarray:
        """The policy's decisions of step ``i`` ([B] bool, True = compute), before the gate."""
        raise NotImplementedError

    def computed(self, ctrl: BranchController, i: int, rows: np.ndarray, err: np.ndarray | None) -> None:
        """The samples ``rows`` computed step ``i``; ``err`` [len(rows)]: the reuse rule's relative
        error there (policies that ask for it: :attr:`wants_error`), NaN where no forecast existed."""

    wants_error = False

    def tolerance(self, ctrl: BranchController) -> np.ndarray | None:
        """Per sample the seeded tolerance of the next rollout step (``error_control`` only)."""
        return None

    def kept(self, i: int) -> bool:
        """Whether step ``i`` is always computed (the first ``keep_first``, the last ``keep_last``)."""
        s = self.settings
        return i < s.keep_first or i >= self.k - s.keep_last


class DiskPolicy(StepPolicy):
    """The paper's DISK (``disk-algorithm.md``): ``m_i = compute if sigma_i else pending``."""

    name = "disk"

    def own(self, ctrl, i, signal):
        return ctrl.sigma | ~ctrl.pending_skip


class NonePolicy(StepPolicy):
    """Every step computed (full compute, the reference)."""

    name = "none"

    def own(self, ctrl, i, signal):
        return ctrl.everyone


class MaskPolicy(StepPolicy):
    """A schedule fixed before the step: the same mask for every sample."""

    mask: np.ndarray

    def own(self, ctrl, i, signal):
        return np.full(ctrl.batch, bool(self.mask[i]))


class UniformPolicy(MaskPolicy):
    """N evenly spaced computed steps, ``floor(j K / N)`` (the last steps are not among them)."""

    name = "uniform"

    def __init__(self, config: DiskConfig) -> None:
        super().__init__(config)
        self.mask = np.zeros(self.k, dtype=bool)
        self.mask[uniform_compute_steps(self.k, config.uniform_count)] = True


def uniform_compute_steps(k: int, n: int) -> list[int]:
    """The N evenly spaced computed steps out of K: ``floor(j * K / N)`` for j = 0..N-1
    (always including step 0)."""
    if not 1 <= n <= k:
        raise ValueError(f"uniform_steps must be in [1, {k}], got {n}")
    return [(j * k) // n for j in range(n)]


def place_steps(times: np.ndarray, density: np.ndarray, n: int, keep_first: int, keep_last: int) -> np.ndarray:
    """A mask of exactly ``n`` computed steps out of K (``times`` [K]: each step's t, ``density``
    [K] > 0: how many computed steps a unit of t deserves there): the first ``keep_first`` and the
    last ``keep_last`` steps, and the others where the cumulative density over t reaches evenly
    spaced levels (the optimal mesh of an error density, equidistributed); steps that two levels
    fall on are filled with the densest free steps."""
    k = len(times)
    if not keep_first + keep_last <= n <= k:
        raise ValueError(f"budget: must be in [{keep_first + keep_last}, {k}] (keep_first + keep_last .. K), got {n}")
    mask = np.zeros(k, dtype=bool)
    mask[:keep_first] = True
    if keep_last:
        mask[k - keep_last :] = True
    free = np.arange(keep_first, k - keep_last)
    m = n - int(mask.sum())
    if m <= 0 or not len(free):
        return mask
    # each free step i stands for [t_i, t_{i+1}): its weight is density x its span of t
    spans = np.diff(np.append(times, 1.0))
    weight = np.maximum(density[free], 1e-12) * np.maximum(spans[free], 1e-12)
    cum = np.concatenate(([0.0], np.cumsum(weight)))
    levels = (np.arange(m) + 0.5) / m * cum[-1]
    picks = np.clip(np.searchsorted(cum, levels, side="right") - 1, 0, len(free) - 1)
    chosen = set(free[picks].tolist())
    for j in free[np.argsort(-weight, kind="stable")]:
        if len(chosen) >= m:
            break
        chosen.add(int(j))
    mask[sorted(chosen)[:m]] = True
    return mask


class FixedPolicy(MaskPolicy):
    """A schedule calibrated offline (SCM-style), the same for every sample and scene: the searched
    mask of the calibration for this K, reuse rule and ``budget`` where it has one and the request
    names neither ``keep_first`` nor ``keep_last`` (:class:`~disk.orchestration.calibration.Schedule`),
    else ``budget`` computed steps placed by the calibrated error density of the reuse rule
    (:func:`place_steps`)."""

    name = "fixed"

    def __init__(self, config: DiskConfig, times: np.ndarray, calibration: BranchCalibration) -> None:
        super().__init__(config)
        s = self.settings
        assert s.budget is not None
        searched = None
        if config.keep_first is None and config.keep_last is None:
            searched = calibration.schedule(self.k, config.reuse_order, s.budget)
        if searched is not None:
            self.mask = np.zeros(self.k, dtype=bool)
            self.mask[searched.steps] = True
        else:
            dens = calibration.density(config.reuse_order, times)
            self.mask = place_steps(times, dens, s.budget, s.keep_first, s.keep_last)


# teacache: a relative input change above this always computes (see TeaCachePolicy.own)
TEACACHE_REL_MAX = 0.5


@dataclass
class AccumulatorState:
    """TeaCache / MagCache per sample: the accumulated indicator and the run of skips."""

    acc: np.ndarray
    ratio: np.ndarray  # MagCache: the product of magnitude ratios since the last computed step


class TeaCachePolicy(StepPolicy):
    """TeaCache: the relative L1 change of the first block's timestep-modulated input between
    consecutive steps (the signal), mapped by the calibrated polynomial to the expected change of
    the output, is accumulated since the last computed step; while the sum stays below ``threshold``
    the step is skipped, otherwise computed and the sum reset."""

    name = "teacache"
    probe = "probe"

    def __init__(self, config: DiskConfig, calibration: BranchCalibration) -> None:
        super().__init__(config)
        self.poly = np.asarray(calibration.teacache, dtype=np.float64)

    def start(self, ctrl):
        return AccumulatorState(np.zeros(ctrl.batch), np.ones(ctrl.batch))

    def own(self, ctrl, i, signal):
        st: AccumulatorState = ctrl.state
        s = self.settings
        if self.kept(i) or signal is None:
            st.acc[:] = 0.0
            return ctrl.everyone
        rel = signal.astype(np.float64)
        # an input that changed by more than TEACACHE_REL_MAX (or not measurably) is never "the same":
        # the calibrated polynomial is only trusted on the small changes it was fitted on
        wild = ~np.isfinite(rel) | (rel > TEACACHE_REL_MAX)
        rel = np.where(wild, 0.0, rel)
        st.acc = st.acc + np.maximum(np.polyval(self.poly, rel), 0.0)
        threshold = s.threshold if s.threshold is not None else 0.0
        m = wild | (st.acc >= threshold) | (ctrl.consecutive_skips >= s.max_run)
        st.acc = np.where(m, 0.0, st.acc)
        return m


class MagCachePolicy(StepPolicy):
    """MagCache: the calibrated ratio of successive velocity magnitudes, gamma_i, is nearly the
    same for every input; skipping since the last computed step costs about ``|1 - prod gamma|``;
    that error is accumulated over the skipped steps, and the step is computed when the sum reaches
    ``threshold`` or after ``max_run`` skips (and in the first ``keep_first`` steps, MagCache's
    retention, and the last ``keep_last``). The decisions are the same for every sample."""

    name = "magcache"

    def __init__(self, config: DiskConfig, times: np.ndarray, grid_end: float, calibration: BranchCalibration) -> None:
        super().__init__(config)
        t = np.append(times, grid_end)
        self.gamma = calibration.magnitude_ratios(t)  # [K]: |u(t_i)| / |u(t_{i-1})|, 1 at i = 0

    def start(self, ctrl):
        return AccumulatorState(np.zeros(ctrl.batch), np.ones(ctrl.batch))

    def own(self, ctrl, i, signal):
        st: AccumulatorState = ctrl.state
        s = self.settings
        if self.kept(i):
            st.acc[:], st.ratio[:] = 0.0, 1.0
            return ctrl.everyone
        ratio = st.ratio * self.gamma[i]
        acc = st.acc + np.abs(1.0 - ratio)
        threshold = s.threshold if s.threshold is not None else 0.0
        m = (acc >= threshold) | (ctrl.consecutive_skips >= s.max_run)
        st.acc = np.where(m, 0.0, acc)
        st.ratio = np.where(m, 1.0, ratio)
        return m


class FirstBlockPolicy(StepPolicy):
    """FirstBlockCache: the first block runs at every step; where its residual changed by less than
    ``threshold`` (relative L1) since the last computed step, the other blocks are skipped and their
    cached residual is added to the first block's output (the final layer still runs: a skip costs a
    block and the head); otherwise the rest runs and its residual is cached."""

    name = "first_block"
    probe = "head"

    def own(self, ctrl, i, signal):
        s = self.settings
        if self.kept(i) or signal is None:
            return ctrl.everyone
        rel = np.nan_to_num(signal.astype(np.float64), nan=np.inf)
        threshold = s.threshold if s.threshold is not None else 0.0
        return (rel >= threshold) | (ctrl.consecutive_skips >= s.max_run)


@dataclass
class ErrorControlState:
    """``error_control`` per sample: the next step it plans to compute, the tolerance of this rollout
    step, the last error and the computes the budget refused."""

    next_at: np.ndarray
    tol: np.ndarray
    refused: np.ndarray
    # budget mode: sum of err^(1 / (q + 1)) over the runs of full order q that ended at a free step
    acc: np.ndarray = field(default_factory=lambda: np.zeros(0))


# the step-size controller's safety factor and its clamps of one run's growth (Hairer-Norsett-Wanner)
EC_SAFETY, EC_MIN_FACTOR, EC_MAX_FACTOR = 0.9, 0.2, 4.0
# budget mode: the shortest run, as a fraction of the even spacing of the budget left (the longest:
# its inverse), so that the budget is neither spent early nor left over
EC_PACE = 0.5
# budget mode: how far the next rollout step's tolerance may move from this one's
EC_SEED_CLAMP = (1 / 16, 16.0)


class ErrorControlPolicy(StepPolicy):
    """Ours: skip runs chosen as an ODE solver chooses its step size.

    At every computed step the controller compares the fresh velocity with what the reuse rule (of
    order q: hold 0, linear 1, taylor2 2) would have given there from the earlier computed ones: an
    a-posteriori estimate ``err`` of the local error of the run just ended, at no extra evaluation
    (relative L1). A forecast over a span tau of t errs like ``C tau^(q+1)``, so the next run spans
    ``tau * clamp(0.9 (tol / err)^(1 / (q + 1)), 0.2, 4)`` of t (at most ``max_run`` steps); the
    first ``keep_first`` and last ``keep_last`` steps are always computed.

    Budget mode (``budget`` N): at most N evaluations per branch and rollout step, the last steps
    reserved, and every run between half and twice the even spacing of what is left (so that a
    tolerance too tight for the budget cannot spend it all early, nor a loose one leave it unspent). The tolerance is seeded across rollout
    steps (as DISK seeds theta): a run of error ``e`` would take ``(e / tol)^(1 / (q + 1))`` runs at
    tolerance ``tol``, so the tolerance that spends the free budget F on what this step measured is
    ``(sum e^(1 / (q + 1)) / F)^(q + 1)`` (clamped to [1/16, 16] times this step's): the next step
    spends its budget where this one's estimates said. Without a budget the tolerance stays
    ``threshold``."""

    name = "error_control"
    wants_error = True

    def start(self, ctrl):
        b = ctrl.batch
        tol = np.asarray(ctrl.theta, dtype=np.float64).copy()
        return ErrorControlState(
            next_at=np.zeros(b, dtype=np.int64), tol=tol, refused=np.zeros(b, dtype=np.int64), acc=np.zeros(b)
        )

    def own(self, ctrl, i, signal):
        st: ErrorControlState = ctrl.state
        s = self.settings
        want = (i >= st.next_at) | np.full(ctrl.batch, self.kept(i))
        if s.budget is None:
            return want
        reserve = s.keep_last if i < self.k - s.keep_last else 0
        left = s.budget - ctrl.evaluations
        allowed = self.kept(i) | (left - reserve > 0)
        refused = want & ~allowed
        st.refused += refused
        # a refused compute waits for the reserved last steps (nothing is left before them)
        st.next_at = np.where(refused, self.k - s.keep_last, st.next_at)
        return want & allowed

    def computed(self, ctrl, i, rows, err):
        st: ErrorControlState = ctrl.state
        s = self.settings
        q = self.config.reuse_order
        times = ctrl.times
        assert times is not None
        k = self.k
        for j, e in zip(rows.tolist(), (np.full(len(rows), np.nan) if err is None else err).tolist()):
            span = ctrl.last_span[j]  # t_i - t of the computed step before (0: none)
            order = min(q, int(ctrl.evaluations[j]) - 2)  # the forecast's order at this step
            if math.isnan(e) or span <= 0 or order < 0:
                st.next_at[j] = i + 1
                continue
            if order == q and i >= s.keep_first and i <= k - s.keep_last:
                st.acc[j] += max(e, 0.0) ** (1.0 / (q + 1))
            tol = st.tol[j]
            factor = EC_MAX_FACTOR if e <= 0 else EC_SAFETY * (tol / e) ** (1.0 / (order + 1))
            new_span = span * min(EC_MAX_FACTOR, max(EC_MIN_FACTOR, factor))
            if s.budget is not None:  # pace: spend the budget at half to twice the even rate
                even = self._even_span(ctrl, i, j)
                new_span = min(max(new_span, EC_PACE * even), even / EC_PACE)
            target = times[i] + new_span
            nxt = int(np.searchsorted(times, target, side="left"))
            st.next_at[j] = min(max(nxt, i + 1), i + 1 + s.max_run, k)

    def _even_span(self, ctrl: BranchController, i: int, j: int) -> float:
        """The span of t each free evaluation left to sample ``j`` would cover if spread evenly up to
        the reserved last steps."""
        s = self.settings
        assert s.budget is not None and ctrl.times is not None
        end = self.k - s.keep_last
        free = s.budget - int(ctrl.evaluations[j]) - s.keep_last
        if free <= 0 or i >= end:
            return math.inf
        t_end = ctrl.times[end] if end < self.k else 1.0
        return float(t_end - ctrl.times[i]) / (free + 1)

    def tolerance(self, ctrl):
        st: ErrorControlState = ctrl.state
        s = self.settings
        if s.budget is None:
            return st.tol.copy()
        q = self.config.reuse_order
        free = max(1, s.budget - s.keep_first - s.keep_last)
        lo, hi = EC_SEED_CLAMP
        want = np.where(st.acc > 0, (st.acc / free) ** (q + 1), st.tol)
        return np.clip(want, st.tol * lo, st.tol * hi)


def make_policy(
    config: DiskConfig,
    times: np.ndarray | None = None,
    grid_end: float = 1.0,
    calibration: BranchCalibration | None = None,
) -> StepPolicy:
    """The rule of ``config.policy`` for one branch (``times`` [K]: the steps' t; ``calibration``:
    the branch's, for the calibrated policies)."""
    name = config.policy
    if name in ("fixed", "teacache", "magcache") and calibration is None:
        raise ValueError(
            f"policy {name}: no calibration for this model (make one with `disk calibrate --policy {name}` "
            "and name it in the calibration setting, DISK_CALIBRATION)"
        )
    if name in ("fixed", "magcache", "error_control") and times is None:
        raise ValueError(f"policy {name}: the controller needs the time grid")
    if name == "disk":
        return DiskPolicy(config)
    if name == "none":
        return NonePolicy(config)
    if name == "uniform":
        return UniformPolicy(config)
    if name == "fixed":
        assert times is not None and calibration is not None
        return FixedPolicy(config, times, calibration)
    if name == "teacache":
        assert calibration is not None
        return TeaCachePolicy(config, calibration)
    if name == "magcache":
        assert times is not None and calibration is not None
        return MagCachePolicy(config, times, grid_end, calibration)
    if name == "first_block":
        return FirstBlockPolicy(config)
    if name == "error_control":
        return ErrorControlPolicy(config)
    raise ValueError(f"policy: unknown {name!r}")
