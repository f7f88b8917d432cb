"""The DISK controller: one per branch and rollout step, holding one state per sample of a batch.

It follows ``disk-algorithm.md`` to the letter. For diffusion step i (sampling order, 0 = noise):

1. ``sigma_i = (i < W_s) or (consecutive_skips == C_max) or (i >= 1 and d_{i-1} <= eps)``
2. ``m_i = compute if sigma_i else pending``
3. the gate (vision only): ``m_i = compute`` where the trajectory's ``sigma_i`` is true
4. compute: evaluate and cache the velocity; skip: form it from the cache (``reuse``);
   ``consecutive_skips`` is reset on compute and incremented on skip
5. ``d_i = mean |x_{i+1} - x_i|`` per sample, float32
6. ``i >= 2``: ``Delta_i = |(d_i + d_{i-2}) / 2 - d_{i-1}|``,
   ``pending = skip iff Delta_i <= theta_s * d_{i-1} and consecutive_skips < C_max``

Diffs are kept in float32 (as measured); the tests on them are made in float64 from those float32
values, so that a reader of a trace (whose floats are written with ``repr``) replays every decision
exactly with plain Python floats.

The decisions come from the step policy's rule (:mod:`.policies`: ``disk``, the above; ``none``,
``uniform``, ``fixed``, ``teacache``, ``magcache``, ``first_block``, ``error_control``); this class
keeps the state every rule shares and the policy's own state (:attr:`BranchController.state`). The
local flags sigma, the diffs and the summaries are recorded for every policy; only ``disk`` lets
them drive the decisions, and only ``disk`` takes the gate. A skipped step's velocity is the reuse
rule's forecast in t from the sample's last computed velocities (``hold``: order 0, ``linear``: 1,
``taylor2``: 2; :meth:`BranchController.forecast`), except under ``first_block``, whose skipped
steps are the network's cheap path (the first block and the cached residual of the others).

Beside sigma, the controller records its three parts (warm-up, cap, stall) and the outcome of the
second-order test without the cap clause (``smooth``), so that an evaluation can say which rule made
each decision, and so that a gate may forward only some of the trajectory's flags
(:data:`GATE_FLAGS`, :func:`gate_force`). The paper's gate, ``trajectory_to_vision``, forwards
sigma itself.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch

from disk_client.protocol import BranchSummary, DiskConfig, Gate, SeedState

from .calibration import BranchCalibration
from .corrector import run_coefficients
from .policies import make_policy, uniform_compute_steps

__all__ = [
    "GATE_FLAGS",
    "SIGMA_PARTS",
    "BranchController",
    "BranchRecord",
    "beta_from_seeds",
    "cross_modal_beta",
    "gate_force",
    "seed_parameters",
    "uniform_compute_steps",
]

# The parts of the trajectory's sigma_i that each gate forwards to the vision branch. The paper's
# gate (``trajectory_to_vision``, the default) forwards sigma_i itself, i.e. all three.
SIGMA_PARTS = ("warmup", "cap", "stall")
GATE_FLAGS: dict[str, tuple[str, ...]] = {
    "trajectory_to_vision": SIGMA_PARTS,
    "trajectory_to_vision_warmup_stall": ("warmup", "stall"),
    "trajectory_to_vision_cap": ("cap",),
    "none": (),
}


def seed_parameters(config: DiskConfig, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeding of a rollout step from the previous step's cross-modal difficulty ``beta`` [B]
    (float64): ``W_s = max(W, floor(gamma * beta * K))``, ``theta_s = theta * (1 + lambda * beta)``.

    ``beta = 0`` gives the configured base values (a fresh rollout)."""
    beta = beta.to(torch.float64)
    k = config.diffusion_steps
    grown = torch.floor(config.gamma * beta * k).to(torch.int64)
    warmup = torch.clamp(grown, min=config.warmup)
    theta = config.theta * (1 + config.lambda_ * beta)
    return warmup, theta


def beta_from_seeds(seeds: Sequence[SeedState | None]) -> torch.Tensor:
    """``beta`` [B] from per-sample seed states (``None``: a fresh rollout, beta 0)."""
    return torch.tensor([0.0 if s is None else s.beta for s in seeds], dtype=torch.float64)


@dataclass
class BranchRecord:
    """What one branch did over one rollout step, for every sample (tensors on the CPU)."""

    decisions: torch.Tensor  # [K, B] bool, True = compute
    safety: torch.Tensor  # [K, B] bool, the local flags sigma_i
    diffs: torch.Tensor  # [K, B] float32, d_i
    forced: torch.Tensor  # [K, B] bool, computes forced by the gate that the branch would have skipped
    # the parts of sigma ("warmup", "cap", "stall": [K, B] bool each; their OR is ``safety``) and
    # ``smooth`` [K, B]: at step i >= 2, whether the second-order test alone passed
    # (``Delta_i <= theta_s d_{i-1}``, the cap clause left out); it sets the pending decision of i + 1
    parts: dict[str, torch.Tensor] | None = None
    smooth: torch.Tensor | None = None
    # [K, B] bool: steps where the policy probed (a partial call: teacache's modulated input,
    # first_block's first block); [K, B] float32: the signal its rule read (NaN: none)
    probes: torch.Tensor | None = None
    signals: torch.Tensor | None = None
    # [B] float64: error_control's seeded tolerance of the next rollout step (None: other policies)
    tolerance: torch.Tensor | None = None

    @property
    def compute(self) -> torch.Tensor:
        return self.decisions.sum(0)

    @property
    def probe_count(self) -> torch.Tensor:
        """Per sample: the partial calls (probes) of this rollout step."""
        if self.probes is None:
            return torch.zeros(self.decisions.shape[1], dtype=torch.int64)
        return self.probes.sum(0)

    def summaries(self) -> list[BranchSummary]:
        k = self.decisions.shape[0]
        comp = self.decisions.sum(0).tolist()
        safe = self.safety.sum(0).tolist()
        tol = [None] * len(comp) if self.tolerance is None else [float(v) for v in self.tolerance.tolist()]
        return [
            BranchSummary(compute=c, skip=k - c, compute_ratio=c / k, safety_ratio=r / k, tolerance=t)
            for c, r, t in zip(comp, safe, tol)
        ]

    def safety_ratio(self) -> torch.Tensor:
        k = self.decisions.shape[0]
        return self.safety.sum(0).to(torch.float64) / k

    # the record as one float32 tensor [B, len(PACKED), K] (for transports; d_i and the signals are
    # float32, every flag is 0 or 1, and error_control's tolerance is rounded to float32 where it is
    # made, so the round trip is exact); the tolerance row holds it at every step (NaN: none)
    PACKED = (
        "decisions",
        "safety",
        "diffs",
        "forced",
        *(f"parts.{p}" for p in SIGMA_PARTS),
        "smooth",
        "probes",
        "signals",
        "tolerance",
    )

    def _packed_row(self, name: str) -> torch.Tensor:
        if name.startswith("parts."):
            return cast(dict, self.parts)[name.removeprefix("parts.")]
        if name == "tolerance":
            k, b = self.decisions.shape
            tol = torch.full((b,), float("nan")) if self.tolerance is None else self.tolerance.to(torch.float32)
            return tol.reshape(1, b).expand(k, b)
        return getattr(self, name)

    def pack(self) -> torch.Tensor:
        if self.parts is None or self.smooth is None or self.probes is None or self.signals is None:
            raise ValueError("record: only a controller's full record (parts, smooth, probes, signals) can be packed")
        rows = [self._packed_row(name).to(torch.float32) for name in self.PACKED]
        return torch.stack(rows).permute(2, 0, 1).contiguous()

    @classmethod
    def unpack(cls, packed: torch.Tensor) -> BranchRecord:
        if packed.dim() != 3 or packed.shape[1] != len(cls.PACKED) or packed.shape[2] < 1:
            raise ValueError(f"record: expected shape [B, {len(cls.PACKED)}, K], got {list(packed.shape)}")
        rows = packed.detach().cpu().permute(1, 2, 0)  # [fields, K, B]
        floats = ("diffs", "signals", "tolerance")  # every other row is a flag
        got = {name: (rows[i] if name in floats else rows[i] != 0).contiguous() for i, name in enumerate(cls.PACKED)}
        parts = {p: got.pop(f"parts.{p}") for p in SIGMA_PARTS}
        tol = got.pop("tolerance")[0].to(torch.float64)
        return cls(**got, parts=parts, tolerance=None if bool(torch.isnan(tol).any()) else tol)


def _l1(a: torch.Tensor, b: torch.Tensor | None = None) -> np.ndarray:
    """Per sample ``mean |a - b|`` (``mean |a|`` without ``b``), float64."""
    d = a if b is None else torch.sub(a, b)
    return d.abs().reshape(a.shape[0], -1).to(torch.float64).mean(1).cpu().numpy()


def _rel_l1(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per sample ``mean |a - b| / mean |b|``, as float32 values (a trace's precision) in float64."""
    n = a.shape[0]
    num = torch.sub(a, b).abs_().reshape(n, -1).to(torch.float64).mean(1)
    den = b.abs().reshape(n, -1).to(torch.float64).mean(1)
    rel = torch.where(den > 0, num / den.clamp_min(1e-300), torch.where(num > 0, torch.inf, 0.0))
    return rel.to(torch.float32).cpu().numpy().astype(np.float64)


class BranchController:
    """Per-branch, per-rollout-step controller state for a batch of B samples.

    The bookkeeping (flags, counters, diffs, decisions) is a handful of numbers per sample: it
    lives on the CPU in numpy arrays of shape [B] / [K, B], vectorised over the samples (a small
    numpy operation costs a fraction of a small torch one, which keeps the controller's share of
    a rollout step low). The cached velocities stay torch tensors on the model's device.

    ``grid`` [K + 1]: the branch's time grid (the policies that read t: ``fixed``, ``magcache``,
    ``error_control``); ``calibration``: the branch's (``fixed``, ``teacache``, ``magcache``).
    Under ``error_control`` ``theta`` [B] is each sample's seeded tolerance.
    """

    def __init__(
        self,
        config: DiskConfig,
        warmup: torch.Tensor,
        theta: torch.Tensor,
        batch: int,
        device: torch.device | str = "cpu",
        grid: torch.Tensor | None = None,
        calibration: BranchCalibration | None = None,
    ) -> None:
        self.config = config
        self.reuse = config.reuse
        self.order = config.reuse_order
        self.k = config.diffusion_steps
        self.max_skips = config.max_skips
        self.eps = config.eps
        self.batch = batch
        self.device = torch.device(device)
        self.warmup = np.asarray(torch.as_tensor(warmup).reshape(batch), dtype=np.int64)
        self.theta = np.asarray(torch.as_tensor(theta).reshape(batch), dtype=np.float64)
        self.consecutive_skips = np.zeros(batch, dtype=np.int64)
        self.pending_skip = np.zeros(batch, dtype=bool)
        self.sigma = np.zeros(batch, dtype=bool)  # sigma_i of the step being decided
        self._stall = np.zeros(batch, dtype=bool)  # d_{i-1} <= eps, for the next decision
        self.decisions = np.zeros((self.k, batch), dtype=bool)
        self.safety = np.zeros((self.k, batch), dtype=bool)
        self.forced = np.zeros((self.k, batch), dtype=bool)
        self.parts = {name: np.zeros((self.k, batch), dtype=bool) for name in SIGMA_PARTS}
        self.smooth = np.zeros((self.k, batch), dtype=bool)
        self.diffs = np.zeros((self.k, batch), dtype=np.float32)
        self.probes = np.zeros((self.k, batch), dtype=bool)
        self.signals = np.full((self.k, batch), np.nan, dtype=np.float32)
        self.everyone = np.ones(batch, dtype=bool)
        grid_np = None if grid is None else np.asarray(torch.as_tensor(grid, dtype=torch.float64).cpu().numpy())
        if grid_np is not None and len(grid_np) != self.k + 1:
            raise ValueError(f"grid: expected {self.k + 1} times, got {len(grid_np)}")
        self.times = None if grid_np is None else grid_np[:-1]
        self._grid = grid_np
        self.corrector = bool(config.corrector)
        if self.corrector and grid_np is None:
            raise ValueError("corrector: the controller needs the time grid")
        self.policy = make_policy(
            config, self.times, 1.0 if grid_np is None else float(grid_np[-1]), calibration=calibration
        )
        self.probe = self.policy.probe
        # velocity history per sample, newest first: the last q + 1 computed evaluations and their
        # times (q the reuse rule's order; error_control forecasts at computed steps as well)
        self._hist: list[torch.Tensor] = []
        self._t = np.zeros((max(1, self.order + 1), batch), dtype=np.float64)
        self.evaluations = np.zeros(batch, dtype=np.int64)
        self.last_span = np.zeros(batch, dtype=np.float64)  # t_i - t of the computed step before
        self._last_i = np.full(batch, -1, dtype=np.int64)  # the sample's last computed step
        self._scale = np.ones(batch, dtype=np.float64)  # error_control: mean |u| of the first computed velocity
        # probes: the previous step's (teacache) or the last computed step's (first_block) indicator,
        # and the cached residual of the blocks after the first (first_block)
        self._indicator: torch.Tensor | None = None
        self._indicator_now: torch.Tensor | None = None
        self._rest: torch.Tensor | None = None
        self.overhead_s = 0.0  # time spent in the controller itself
        self._step = 0  # the step being decided
        self.state = self.policy.start(self)

    # -- steps 1-3: flags and decision ---------------------------------------------------------
    def decide(self, i: int, force=None, signal: np.ndarray | None = None) -> np.ndarray:
        """The decision of diffusion step ``i`` for every sample: a [B] bool array, True = compute.

        ``force`` [B] bool: the gate (the trajectory's sigma_i); it forces compute (policy ``disk``
        only) but does not change this branch's own sigma_i. ``signal`` [B]: what the policy's probe
        measured at this step (:meth:`measure`)."""
        t0 = time.perf_counter()
        warm = i < self.warmup
        cap = self.consecutive_skips == self.max_skips
        stall = self._stall if i >= 1 else np.zeros(self.batch, dtype=bool)
        sigma = warm | cap | stall
        self.sigma = sigma
        self._step = i
        self.parts["warmup"][i], self.parts["cap"][i], self.parts["stall"][i] = warm, cap, stall
        own = self.policy.own(self, i, signal)
        if i == 0 and not own.all():
            raise RuntimeError(f"policy {self.policy.name}: step 0 must compute (nothing to reuse before it)")
        m = own
        if force is not None and self.policy.name == "disk":
            force = np.asarray(force, dtype=bool).reshape(self.batch)
            m = own | force
            self.forced[i] = force & ~own
        self.safety[i] = sigma
        self.decisions[i] = m
        self.consecutive_skips = np.where(m, 0, self.consecutive_skips + 1)
        self.overhead_s += time.perf_counter() - t0
        return m

    def measure(self, i: int, indicator: torch.Tensor) -> np.ndarray:
        """The signal of step ``i`` from the policy's probe (every sample probed): teacache the
        relative L1 change of the modulated input since step i - 1, first_block that of the first
        block's residual since the sample's last computed step; NaN at step 0."""
        t0 = time.perf_counter()
        self.probes[i] = True
        if self._indicator is None:
            sig = np.full(self.batch, np.nan)
        else:
            sig = _rel_l1(indicator, self._indicator)
        self.signals[i] = sig
        if self.probe == "probe":
            self._indicator = indicator
        else:  # first_block: the reference moves at computed steps only (see velocity)
            self._indicator_now = indicator
        self.overhead_s += time.perf_counter() - t0
        return self.signals[i].astype(np.float64)

    # -- step 4: caching and reuse --------------------------------------------------------------
    def forecast(self, t_i: float, rows: np.ndarray | None = None) -> torch.Tensor:
        """The reuse rule's velocity at ``t_i`` for the samples ``rows`` (None: all): a forecast in
        t of order ``min(q, evaluations - 1)`` from each sample's last computed velocities (Newton's
        divided differences; order 1 is the contract's ``linear``, order 0 ``hold``)."""
        assert self._hist, "a forecast before any computed step"
        ev = self.evaluations if rows is None else self.evaluations[rows]
        order = np.minimum(self.order, ev - 1)
        sel = (lambda a: a) if rows is None else (lambda a: a.index_select(0, torch.from_numpy(rows).to(a.device)))
        ua = sel(self._hist[0])
        top = int(order.max()) if len(order) else 0
        if top == 0:
            return ua
        ta = self._t[0] if rows is None else self._t[0][rows]
        tb = self._t[1] if rows is None else self._t[1][rows]
        with np.errstate(divide="ignore", invalid="ignore"):
            c1 = np.where(order >= 1, (t_i - ta) / (ta - tb), 0.0)
        shape = (-1, *([1] * (ua.dim() - 1)))

        def coef(c: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(c).to(device=ua.device, dtype=ua.dtype).reshape(shape)

        ub = sel(self._hist[1])
        if top == 1:
            return ua + coef(c1) * (ua - ub)
        tc = self._t[2] if rows is None else self._t[2][rows]
        uc = sel(self._hist[2]) if len(self._hist) > 2 else ub
        with np.errstate(divide="ignore", invalid="ignore"):
            w = (t_i - ta) * (t_i - tb) / (ta - tc)
            c1b = np.where(order >= 2, c1 + w / (ta - tb), c1)
            c2 = np.where(order >= 2, -w / (tb - tc), 0.0)
        return ua + coef(c1b) * (ua - ub) + coef(c2) * (ub - uc)

    def _push(self, t_i: float, rows: np.ndarray, computed: torch.Tensor) -> None:
        """Add the fresh velocities of ``rows`` to their history (out of place: a tensor handed out
        before is never written)."""
        depth = self._t.shape[0]
        n = len(rows)
        if n == self.batch and not self._hist:
            self._hist = [computed]
        elif n == self.batch:
            self._hist = [computed, *self._hist][:depth]
        else:
            idx = torch.from_numpy(rows).to(computed.device)
            if not self._hist:
                raise RuntimeError("a skip before any computed step: step 0 must compute")
            old = self._hist
            new = []
            for level in range(min(depth, len(old) + 1)):
                base = old[level] if level < len(old) else old[-1]
                src = computed if level == 0 else old[level - 1]
                fresh = base.clone()
                fresh.index_copy_(0, idx, src if level == 0 else src.index_select(0, idx))
                new.append(fresh)
            self._hist = new
        if self.policy.wants_error:
            first = self.evaluations[rows] == 0
            if first.any():
                sel = np.flatnonzero(first)
                mag = _l1(computed)[sel]
                self._scale[rows[sel]] = np.where(mag > 0, mag, 1.0)
        self._t[1:, rows] = self._t[:-1, rows]
        self.last_span[rows] = np.where(self.evaluations[rows] > 0, t_i - self._t[0, rows], 0.0)
        self._t[0, rows] = t_i
        self._last_i[rows] = self._step
        self.evaluations[rows] += 1

    def velocity(
        self,
        t_i: float,
        mask: np.ndarray,
        idx: torch.Tensor,
        computed: torch.Tensor | None,
        skipped: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The velocity of every sample at step ``i`` (time ``t_i``): ``computed`` [n, ...] are the
        fresh evaluations of the samples ``idx`` (the True entries of ``mask``); the others are
        the reuse rule's forecast, or ``skipped`` [B - n, ...] where the network gave them (first_block)."""
        t0 = time.perf_counter()
        n = int(idx.numel())
        rows = idx.cpu().numpy() if n else np.zeros(0, dtype=np.int64)
        err = None
        if n and self.policy.wants_error and self._hist:
            assert computed is not None
            had = self.evaluations[rows] > 0
            err = np.full(n, np.nan)
            if had.any():
                # the forecast's absolute error, in units of the sample's velocity scale (its first
                # computed velocity's mean |u|): what a skipped step costs is dt |u - forecast|
                j = np.flatnonzero(had)
                fresh = computed.index_select(0, torch.from_numpy(j).to(computed.device))
                err[j] = _l1(self.forecast(t_i, rows[j]), fresh) / self._scale[rows[j]]
        applied = computed
        if n and self.corrector and skipped is None:
            assert computed is not None
            delta = self._correction(t_i, rows, computed)
            if delta is not None:
                applied = computed + delta
        if n == self.batch:
            assert computed is not None and applied is not None
            self._push(t_i, rows, computed)
            self._computed(rows, err)
            self.overhead_s += time.perf_counter() - t0
            return applied
        if not self._hist:
            raise RuntimeError("a skip before any computed step: step 0 must compute")
        if skipped is not None:
            u = torch.empty_like(self._hist[0])
            others = torch.from_numpy(np.flatnonzero(~mask)).to(u.device)
            u.index_copy_(0, others, skipped.to(u.dtype))
        elif self.order == 0 or bool((self.evaluations < 2).all()):
            u = self._hist[0]  # hold (the sampler never writes into it)
        else:
            u = self.forecast(t_i)
        if n:
            assert computed is not None and applied is not None
            u = u.clone() if u is self._hist[0] else u
            u.index_copy_(0, idx.to(u.device), applied)
            self._push(t_i, rows, computed)
            self._computed(rows, err)
        self.overhead_s += time.perf_counter() - t0
        return u

    def _correction(self, t_i: float, rows: np.ndarray, computed: torch.Tensor) -> torch.Tensor | None:
        """The corrector (``corrector`` on, :mod:`.corrector`): the shift of each sample of ``rows``
        whose computed step ends a skip run, as the velocity to add at this step ([len(rows), ...]:
        the shift over ``h_i``, which the sampler's ``x + h_i u`` carries), or ``None`` where no row
        ends a run."""
        i, g = self._step, self._grid
        assert g is not None
        order = np.minimum(self.order, self.evaluations[rows] - 1)
        got = run_coefficients(g, i, t_i, self._last_i[rows], self._t[:, rows].T, order)
        if got is None:
            return None
        c_new, c_hist = got
        h_i = float(g[i + 1] - g[i])
        shape = (-1, *([1] * (computed.dim() - 1)))

        def coef(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a / h_i).to(device=computed.device, dtype=computed.dtype).reshape(shape)

        ridx = None if len(rows) == self.batch else torch.from_numpy(rows).to(computed.device)
        delta = coef(c_new) * computed
        for k in range(min(c_hist.shape[1], len(self._hist))):
            if c_hist[:, k].any():
                h = self._hist[k]
                delta = delta + coef(c_hist[:, k]) * (h if ridx is None else h.index_select(0, ridx))
        return delta

    def _computed(self, rows: np.ndarray, err: np.ndarray | None) -> None:
        i = self._step
        if err is not None:
            self.signals[i, rows] = err
            err = self.signals[i, rows].astype(np.float64)  # the rule reads what the trace records
        if self.probe == "head" and self._indicator_now is not None:
            now = self._indicator_now
            sub = now if len(rows) == self.batch else now.index_select(0, torch.from_numpy(rows).to(now.device))
            self._indicator = _with_rows(self._indicator, rows, sub, self.batch)
        self.policy.computed(self, i, rows, err)

    def cache_rest(self, rows: np.ndarray, rest: torch.Tensor) -> None:
        """first_block: the residual of the blocks after the first, of the samples ``rows`` that
        just ran them."""
        self._rest = _with_rows(self._rest, rows, rest, self.batch)

    def cached_rest(self, rows: np.ndarray) -> torch.Tensor:
        if self._rest is None:
            raise RuntimeError("first_block: a skip before the rest of the network ever ran")
        return self._rest.index_select(0, torch.from_numpy(rows).to(self._rest.device))

    def replay(self, i: int, diff: float, signal: float | None, force=None) -> bool:
        """Step ``i`` of a trace's sample (batch 1) from what it recorded: the probe's or the
        reuse rule's signal (NaN or None: none), the gate's force, the diff. The bookkeeping of a
        computed step (evaluation count, times) is kept as in a run; returns the decision."""
        sig = np.array([np.nan if signal is None else signal], dtype=np.float32)
        probed = self.probe is not None
        if probed:
            self.probes[i] = True
            self.signals[i] = sig
        m = self.decide(i, force, sig.astype(np.float64) if probed else None)
        if m[0]:
            rows = np.zeros(1, dtype=np.int64)
            t_i = float(self.times[i]) if self.times is not None else 0.0
            self.last_span[0] = t_i - self._t[0, 0] if self.evaluations[0] > 0 else 0.0
            self._t[1:, 0] = self._t[:-1, 0]
            self._t[0, 0] = t_i
            self._last_i[0] = i
            self.evaluations[0] += 1
            err = None
            if self.policy.wants_error:
                self.signals[i] = sig
                err = sig.astype(np.float64)
            self.policy.computed(self, i, rows, err)
        self.observe_diff(i, np.array([diff], dtype=np.float32))
        return bool(m[0])

    # -- steps 5-6: diff and next pending decision ----------------------------------------------
    def observe(self, i: int, x: torch.Tensor, x_next: torch.Tensor) -> np.ndarray:
        """Measure ``d_i = mean |x_{i+1} - x_i|`` per sample (float32) and set the pending decision."""
        t0 = time.perf_counter()
        d = torch.sub(x_next, x).abs_().reshape(self.batch, -1).to(torch.float32).mean(dim=1).cpu().numpy()
        self.overhead_s += time.perf_counter() - t0
        self.observe_diff(i, d)
        return d

    def observe_diff(self, i: int, d) -> None:
        """Step 6 from a given diff ``d_i`` [B] (float32): what replaying a trace uses."""
        t0 = time.perf_counter()
        self.diffs[i] = np.asarray(d, dtype=np.float32).reshape(self.batch)
        d0 = self.diffs[i].astype(np.float64)
        self._stall = d0 <= self.eps
        if i >= 2:
            d1 = self.diffs[i - 1].astype(np.float64)
            d2 = self.diffs[i - 2].astype(np.float64)
            delta = np.abs((d0 + d2) / 2 - d1)
            self.smooth[i] = delta <= self.theta * d1
            self.pending_skip = self.smooth[i] & (self.consecutive_skips < self.max_skips)
        else:
            self.pending_skip = np.zeros(self.batch, dtype=bool)
        self.overhead_s += time.perf_counter() - t0

    def record(self) -> BranchRecord:
        tol = self.policy.tolerance(self)
        return BranchRecord(
            decisions=torch.from_numpy(self.decisions.copy()),
            safety=torch.from_numpy(self.safety.copy()),
            diffs=torch.from_numpy(self.diffs.copy()),
            forced=torch.from_numpy(self.forced.copy()),
            parts={name: torch.from_numpy(a.copy()) for name, a in self.parts.items()},
            smooth=torch.from_numpy(self.smooth.copy()),
            probes=torch.from_numpy(self.probes.copy()),
            signals=torch.from_numpy(self.signals.copy()),
            # rounded to float32, so that every transport carries the same value (see PACKED)
            tolerance=None if tol is None else torch.from_numpy(np.asarray(tol, dtype=np.float32).astype(np.float64)),
        )


def _with_rows(old: torch.Tensor | None, rows: np.ndarray, sub: torch.Tensor, batch: int) -> torch.Tensor:
    """A [batch, ...] tensor: ``old`` (zeros where None) with the rows ``rows`` replaced by ``sub``
    [len(rows), ...]; out of place."""
    if len(rows) == batch:
        return sub
    out = torch.zeros((batch, *sub.shape[1:]), dtype=sub.dtype, device=sub.device) if old is None else old.clone()
    out.index_copy_(0, torch.from_numpy(rows).to(out.device), sub)
    return out


def gate_force(gate: Gate, trajectory: BranchRecord) -> torch.Tensor | None:
    """The vision computes ``[K, B]`` bool that ``gate`` forces from the trajectory's record, or
    ``None`` for gate ``none``. ``trajectory_to_vision`` (the paper's) forwards the trajectory's
    sigma_i as it is; the other gates forward the OR of the parts of sigma they name."""
    flags = GATE_FLAGS[gate]
    if not flags:
        return None
    if flags == SIGMA_PARTS:
        return trajectory.safety
    if trajectory.parts is None:
        raise ValueError(f"gate {gate}: the trajectory record carries no parts of sigma")
    out = torch.zeros_like(trajectory.safety)
    for name in flags:
        out |= trajectory.parts[name]
    return out


def cross_modal_beta(trajectory: BranchRecord, vision: BranchRecord) -> torch.Tensor:
    """``beta_s = max(rho_vision, rho_trajectory)`` per sample (float64)."""
    return torch.maximum(vision.safety_ratio(), trajectory.safety_ratio())
