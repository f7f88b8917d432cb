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

Policies: ``disk`` (the above), ``none`` (every step computed), ``uniform`` (a fixed set of N evenly
spaced computed steps). The local flags sigma, the diffs and the summaries are recorded for every
policy; only ``disk`` lets them drive the decisions.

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

from ..schemas import BranchSummary, DiskConfig, Gate, SeedState

# The parts of the trajectory's sigma_i that each gate forwards to the vision branch. The paper's
# gate (``trajectory_to_vision``, the default) forwards sigma_i itself, i.e. all three.
SIGMA_PARTS = ("warmup", "cap", "stall")
GATE_FLAGS: dict[str, tuple[str, ...]] = {
    "trajectory_to_vision": SIGMA_PARTS,
    "trajectory_to_vision_warmup_stall": ("warmup", "stall"),
    "trajectory_to_vision_cap": ("cap",),
    "none": (),
}


def uniform_compute_steps(k: int, n: int) -> list[int]:
    """The N evenly spaced computed steps out of K: ``floor(j * K / N)`` for j = 0..N-1
    (always including step 0)."""
    if not 1 <= n <= k:
        raise ValueError(f"uniform_steps must be in [1, {k}], got {n}")
    return [(j * k) // n for j in range(n)]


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

    @property
    def compute(self) -> torch.Tensor:
        return self.decisions.sum(0)

    def summaries(self) -> list[BranchSummary]:
        k = self.decisions.shape[0]
        comp = self.decisions.sum(0).tolist()
        safe = self.safety.sum(0).tolist()
        return [
            BranchSummary(compute=c, skip=k - c, compute_ratio=c / k, safety_ratio=r / k) for c, r in zip(comp, safe)
        ]

    def safety_ratio(self) -> torch.Tensor:
        k = self.decisions.shape[0]
        return self.safety.sum(0).to(torch.float64) / k

    # the record as one float32 tensor [B, len(PACKED), K] (for transports; d_i are float32 and
    # every flag is 0 or 1, so the round trip is exact)
    PACKED = ("decisions", "safety", "diffs", "forced", *(f"parts.{p}" for p in SIGMA_PARTS), "smooth")

    def _packed_row(self, name: str) -> torch.Tensor:
        if name.startswith("parts."):
            return cast(dict, self.parts)[name.removeprefix("parts.")]
        return getattr(self, name)

    def pack(self) -> torch.Tensor:
        if self.parts is None or self.smooth is None:
            raise ValueError("record: only a controller's full record (parts and smooth) can be packed")
        rows = [self._packed_row(name).to(torch.float32) for name in self.PACKED]
        return torch.stack(rows).permute(2, 0, 1).contiguous()

    @classmethod
    def unpack(cls, packed: torch.Tensor) -> BranchRecord:
        if packed.dim() != 3 or packed.shape[1] != len(cls.PACKED):
            raise ValueError(f"record: expected shape [B, {len(cls.PACKED)}, K], got {list(packed.shape)}")
        rows = packed.detach().cpu().permute(1, 2, 0)  # [fields, K, B]
        # every row but the float32 diffs is a flag
        got = {name: (rows[i] if name == "diffs" else rows[i] != 0).contiguous() for i, name in enumerate(cls.PACKED)}
        parts = {p: got.pop(f"parts.{p}") for p in SIGMA_PARTS}
        return cls(**got, parts=parts)


class BranchController:
    """Per-branch, per-rollout-step controller state for a batch of B samples.

    The bookkeeping (flags, counters, diffs, decisions) is a handful of numbers per sample: it
    lives on the CPU in numpy arrays of shape [B] / [K, B], vectorised over the samples (a small
    numpy operation costs a fraction of a small torch one, which keeps the controller's share of
    a rollout step low). The cached velocities stay torch tensors on the model's device.
    """

    def __init__(
        self,
        config: DiskConfig,
        warmup: torch.Tensor,
        theta: torch.Tensor,
        batch: int,
        device: torch.device | str = "cpu",
    ) -> None:
        self.config = config
        self.policy = config.policy
        self.reuse = config.reuse
        self.k = config.diffusion_steps
        self.max_skips = config.max_skips
        self.eps = config.eps
        self.batch = batch
        self.device = torch.device(device)
        self.warmup = np.asarray(torch.as_tensor(warmup).reshape(batch), dtype=np.int64)
        self.theta = np.asarray(torch.as_tensor(theta).reshape(batch), dtype=np.float64)
        self.consecutive_skips = np.zeros(batch, dtype=np.int64)
        self.pending_skip = np.zeros(batch, dtype=bool)
        self._stall = np.zeros(batch, dtype=bool)  # d_{i-1} <= eps, for the next decision
        self.decisions = np.zeros((self.k, batch), dtype=bool)
        self.safety = np.zeros((self.k, batch), dtype=bool)
        self.forced = np.zeros((self.k, batch), dtype=bool)
        self.parts = {name: np.zeros((self.k, batch), dtype=bool) for name in SIGMA_PARTS}
        self.smooth = np.zeros((self.k, batch), dtype=bool)
        self.diffs = np.zeros((self.k, batch), dtype=np.float32)
        self._all = np.ones(batch, dtype=bool)
        self._uniform: np.ndarray | None = None
        if self.policy == "uniform":
            self._uniform = np.zeros(self.k, dtype=bool)
            self._uniform[uniform_compute_steps(self.k, config.uniform_count)] = True
        # velocity cache: the last computed evaluation per sample (and, for reuse "linear", the one
        # before, with their times)
        self._cache: torch.Tensor | None = None
        self._prev: torch.Tensor | None = None
        self._t_last = np.zeros(batch, dtype=np.float64)
        self._t_prev = np.zeros(batch, dtype=np.float64)
        self._evals = np.zeros(batch, dtype=np.int64)
        self.overhead_s = 0.0  # time spent in the controller itself

    # -- steps 1-3: flags and decision ---------------------------------------------------------
    def decide(self, i: int, force=None) -> np.ndarray:
        """The decision of diffusion step ``i`` for every sample: a [B] bool array, True = compute.

        ``force`` [B] bool: the gate (the trajectory's sigma_i); it forces compute but does not
        change this branch's own sigma_i."""
        t0 = time.perf_counter()
        warm = i < self.warmup
        cap = self.consecutive_skips == self.max_skips
        stall = self._stall if i >= 1 else np.zeros(self.batch, dtype=bool)
        sigma = warm | cap | stall
        self.parts["warmup"][i], self.parts["cap"][i], self.parts["stall"][i] = warm, cap, stall
        if self.policy == "disk":
            own = sigma | ~self.pending_skip
        elif self.policy == "none":
            own = self._all
        else:  # uniform
            assert self._uniform is not None
            own = np.full(self.batch, self._uniform[i])
        m = own
        if force is not None and self.policy == "disk":
            force = np.asarray(force, dtype=bool).reshape(self.batch)
            m = own | force
            self.forced[i] = force & ~own
        self.safety[i] = sigma
        self.decisions[i] = m
        self.consecutive_skips = np.where(m, 0, self.consecutive_skips + 1)
        self.overhead_s += time.perf_counter() - t0
        return m

    # -- step 4: caching and reuse --------------------------------------------------------------
    def velocity(
        self,
        t_i: float,
        mask: np.ndarray,
        idx: torch.Tensor,
        computed: torch.Tensor | None,
    ) -> torch.Tensor:
        """The velocity of every sample at step ``i`` (time ``t_i``): ``computed`` [n, ...] are the
        fresh evaluations of the samples ``idx`` (the True entries of ``mask``); the others are
        formed from their cache."""
        t0 = time.perf_counter()
        n = int(idx.numel())
        linear = self.reuse == "linear"
        if n == self.batch:
            assert computed is not None
            if linear:
                self._prev = self._cache
                self._t_prev = self._t_last.copy()
            self._cache = computed
            self._t_last[:] = t_i
            self._evals += 1
            self.overhead_s += time.perf_counter() - t0
            return computed
        if self._cache is None:
            raise RuntimeError("a skip before any computed step: step 0 must compute")
        if n == 0 and not (linear and self._prev is not None):
            # every sample holds its cached velocity (the sampler never writes into it)
            self.overhead_s += time.perf_counter() - t0
            return self._cache
        if n == 0 and bool((self._evals >= 2).all()):
            # every sample extrapolates from its last two evaluations
            assert self._prev is not None  # n == 0 here only past the return above: linear with a _prev
            coef = (t_i - self._t_last) / (self._t_last - self._t_prev)
            coef_t = torch.from_numpy(coef).to(device=self._cache.device, dtype=self._cache.dtype)
            coef_t = coef_t.reshape(-1, *([1] * (self._cache.dim() - 1)))
            u = self._cache + coef_t * (self._cache - self._prev)
            self.overhead_s += time.perf_counter() - t0
            return u
        u = self._cache.clone()
        if linear and self._prev is not None:
            two = ~mask & (self._evals >= 2)
            if two.any():
                j = np.flatnonzero(two)
                coef = (t_i - self._t_last[j]) / (self._t_last[j] - self._t_prev[j])
                coef_t = torch.from_numpy(coef).to(device=u.device, dtype=u.dtype)
                coef_t = coef_t.reshape(-1, *([1] * (u.dim() - 1)))
                jd = torch.from_numpy(j).to(u.device)
                ua, ub = self._cache.index_select(0, jd), self._prev.index_select(0, jd)
                u.index_copy_(0, jd, ua + coef_t * (ua - ub))
        if n:
            assert computed is not None
            idx_d = idx.to(u.device)
            ic = idx.cpu().numpy()
            if linear:
                prev = self._cache.clone() if self._prev is None else self._prev.clone()
                prev.index_copy_(0, idx_d, self._cache.index_select(0, idx_d))
                self._prev = prev
                self._t_prev[ic] = self._t_last[ic]
            cache = self._cache.clone()
            cache.index_copy_(0, idx_d, computed)
            self._cache = cache
            self._t_last[ic] = t_i
            self._evals[ic] += 1
            u.index_copy_(0, idx_d, computed)
        self.overhead_s += time.perf_counter() - t0
        return u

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
        return BranchRecord(
            decisions=torch.from_numpy(self.decisions.copy()),
            safety=torch.from_numpy(self.safety.copy()),
            diffs=torch.from_numpy(self.diffs.copy()),
            forced=torch.from_numpy(self.forced.copy()),
            parts={name: torch.from_numpy(a.copy()) for name, a in self.parts.items()},
            smooth=torch.from_numpy(self.smooth.copy()),
        )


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
