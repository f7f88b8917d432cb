"""The rollout engine: Epona's chain-of-forward loop with DISK on both branches.

Per rollout step: MST over the context window -> TrajDiT sampling (trajectory controller) -> the
first predicted pose conditions VisDiT sampling (vision controller, gated by the trajectory's
safety flags) -> decode the frame -> slide the window (the new latent and the new ego motion are
appended, the oldest dropped) -> the step's summaries seed the next step.

This module holds no transport code. The networks are reached through :class:`Networks`, whose
calls are coroutines: the embedded engine uses :class:`LocalNetworks` (which never suspends, so
:func:`run_sync` drives it without an event loop), and the Triton orchestrator fills the same
calls with BLS requests.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, field
from typing import TypeVar, cast

import torch

from disk_client.protocol import (
    BRANCHES,
    CALIBRATED_POLICIES,
    MAX_POSE_ABS,
    PROBING_POLICIES,
    DiskConfig,
    Gate,
    SeedState,
)

from ..models.base import Cond, State, WorldModel, gather_cond
from .calibration import BranchCalibration, calibration_of
from .controller import BranchController, BranchRecord, beta_from_seeds, cross_modal_beta, gate_force, seed_parameters
from .policies import resolve
from .sampler import Partial, sample_branch

T = TypeVar("T")
BRANCH_ID = {"trajectory": 0, "vision": 1}
_Cancel = Callable[[], bool] | None  # a rollout's cancellation check (None: never cancelled)


def run_sync(coro: Coroutine[object, object, T]) -> T:
    """Drive a coroutine that never suspends (the embedded networks) to its result."""
    try:
        coro.send(None)
    except StopIteration as stop:
        return stop.value
    coro.close()
    raise RuntimeError("the coroutine suspended: run it in an event loop instead of run_sync")


def noise_seed(seed: int, step: int, branch: str) -> int:
    """The seed of the initial noise of one sample, rollout step and branch."""
    return (seed * 1_000_003 + step * 2 + BRANCH_ID[branch]) % (2**63 - 1)


def initial_noise(seed: int, step: int, branch: str, shape: Sequence[int]) -> torch.Tensor:
    g = torch.Generator().manual_seed(noise_seed(seed, step, branch))
    return torch.randn(*shape, generator=g, dtype=torch.float32)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class BranchSampling:
    """What sampling one branch over its K diffusion steps needs besides the networks: the
    settings, each sample's seeded W_s and theta_s, the time grid and, for the vision, the gate's
    forced computes ``force`` [K, B] (``None``: no gate)."""

    branch: str  # "trajectory" or "vision"
    config: DiskConfig
    warmup: torch.Tensor  # [B] int64
    theta: torch.Tensor  # [B] float64
    grid: torch.Tensor  # [K + 1] float64
    force: torch.Tensor | None = None


@dataclass
class Sampled:
    """One branch sampled: the clean sample, the controller's record, its own time."""

    x: torch.Tensor
    record: BranchRecord
    controller_s: float

    @property
    def calls(self) -> int:
        """Network calls the sampler made: one per diffusion step that computes any sample."""
        return int(self.record.decisions.any(dim=1).sum())

    @property
    def probe_calls(self) -> int:
        """Partial calls (probes) the sampler made: one per diffusion step that probes any sample."""
        return 0 if self.record.probes is None else int(self.record.probes.any(dim=1).sum())


class Networks:
    """The network calls of a rollout step. The embedded implementation calls the model in
    process; a transport overrides the methods with remote calls.

    :meth:`sample` is the one branch-sampling loop (the controller and the sampler over the branch's
    network calls). A transport may instead send the whole of it to where the network runs, which
    runs this same method over its in-process networks (the Triton branch models do)."""

    async def sample(
        self,
        plan: BranchSampling,
        x: torch.Tensor,
        cond: Cond,
        pose: torch.Tensor | None = None,
        cancelled: Callable[[], bool] | None = None,
    ) -> Sampled:
        """Sample one branch from its initial noise ``x`` [B, ...]; ``pose`` [B, 3] conditions the
        vision."""
        if plan.branch not in BRANCH_ID:
            raise ValueError(f"branch: one of {', '.join(BRANCH_ID)}, got {plan.branch!r}")
        if plan.branch == "vision" and pose is None:
            raise ValueError("pose: the vision branch needs the first predicted pose")
        b, dev = x.shape[0], x.device
        cal = self.calibration(plan.branch) if plan.config.policy in CALIBRATED_POLICIES else None
        ctrl = BranchController(plan.config, plan.warmup, plan.theta, b, dev, grid=plan.grid, calibration=cal)
        branch = plan.branch

        def inputs(idx: torch.Tensor | None) -> tuple[Cond, torch.Tensor | None]:
            i = None if idx is None else idx.to(dev)
            p = None if pose is None or i is None else pose.index_select(0, i)
            return gather_cond(cond, i), (pose if i is None else p)

        async def evaluate(xs: torch.Tensor, t: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
            c, p = inputs(idx)
            if branch == "trajectory":
                return await self.trajectory(xs, t, c)
            return await self.vision(xs, t, c, cast(torch.Tensor, p))

        networks = self

        class Calls(Partial):
            async def probe(self, xs, t, idx):
                return await networks.probe(branch, xs, t, *inputs(idx))

            async def head(self, xs, t, idx):
                return await networks.head(branch, xs, t, *inputs(idx))

            async def rest(self, state, idx):
                return await networks.rest(branch, state)

            async def finish(self, state, rest, idx):
                return await networks.finish(branch, state, rest)

        out = await sample_branch(ctrl, evaluate, x, plan.grid, force=plan.force, cancelled=cancelled, partial=Calls())
        return Sampled(out, ctrl.record(), ctrl.overhead_s)

    @property
    def can_probe(self) -> bool:
        """Whether these networks offer the partial calls (probe, head, rest, finish) that the
        probing policies (teacache, first_block) need."""
        model = getattr(self, "model", None)
        return bool(getattr(model, "supports_probes", False))

    def policy_problem(self, config: DiskConfig) -> str | None:
        """Why ``config.policy`` cannot run on these networks (None: it can): a probing policy on
        networks without partial calls, a calibrated policy without a calibration."""
        name = config.policy
        if name in PROBING_POLICIES and not self.can_probe:
            return (
                f"{name} needs probes (partial network calls), which this model or transport does not offer "
                f"(models with transformer blocks do, through triton_sampling per_branch on Triton)"
            )
        if name in CALIBRATED_POLICIES:
            try:
                missing = [b for b in BRANCHES if self.calibration(b) is None]
            except ValueError as e:
                return f"{name}: {e}"
            if missing:
                return (
                    f"{name} needs a calibration and this model has none (make one with `disk calibrate --policy "
                    f"{name}` and name it in the calibration setting, DISK_CALIBRATION)"
                )
        return None

    def calibration(self, branch: str) -> BranchCalibration | None:
        """The branch's calibration for the calibrated policies: that of the networks' model (the
        ``calibration`` setting, else the one shipped for it), or None."""
        model = getattr(self, "model", None)
        if model is None:
            return None
        cal = calibration_of(model)
        return None if cal is None else cal.branches[branch]

    async def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        raise NotImplementedError

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        raise NotImplementedError

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    async def decode(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    # partial calls of a branch network, for the step policies that cache (see WorldModel.probe,
    # head, rest, finish): ``branch`` "trajectory" or "vision", ``pose`` the vision's (None for the
    # trajectory); a state is a dict of batch-first tensors
    async def probe(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> torch.Tensor:
        """TeaCache's indicator [b, L, w] (float32): the first block's modulated ``x`` input."""
        raise NotImplementedError

    async def head(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> State:
        """The input embeddings and the first double-stream block: the state (``x``, ``ctx``,
        ``vec``, ``residual`` and what the output needs)."""
        raise NotImplementedError

    async def rest(self, branch: str, state: State) -> State:
        """The rest of the network on a head state: ``velocity`` and ``rest`` (the residual of the
        blocks after the first)."""
        raise NotImplementedError

    async def finish(self, branch: str, state: State, rest: torch.Tensor) -> torch.Tensor:
        """The velocity from a head state and a (cached) ``rest`` residual: the final layer only."""
        raise NotImplementedError


class LocalNetworks(Networks):
    """The in-process networks of a :class:`WorldModel`."""

    def __init__(self, model: WorldModel) -> None:
        self.model = model

    async def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        return self.model.condition(latents, poses)

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        return self.model.trajectory_velocity(x, t, cond)

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        return self.model.vision_velocity(x, t, cond, pose)

    async def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.model.codec.decode(latents)

    async def probe(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> torch.Tensor:
        with torch.inference_mode():
            return self.model.probe(branch, x, t, cond, pose)

    async def head(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> State:
        with torch.inference_mode():
            return self.model.head(branch, x, t, cond, pose)

    async def rest(self, branch: str, state: State) -> State:
        with torch.inference_mode():
            return self.model.rest(branch, state)

    async def finish(self, branch: str, state: State, rest: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return self.model.finish(branch, state, rest)


@dataclass
class RolloutState:
    """The autoregressive state of a batch of rollouts between two rollout steps."""

    latents: torch.Tensor  # [B, T, tokens, C] the context window's latents
    poses: torch.Tensor  # [B, T, 3] the context window's ego motions (physical units)
    beta: torch.Tensor  # [B] float64: the previous step's beta_s (0: a fresh rollout)
    seeds: list[int]  # per-sample noise seeds
    step: int = 0
    # error_control: per branch [B] float64, the seeded tolerance of the next step (NaN: none yet)
    tolerance: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.latents.shape[0]


@dataclass
class StepResult:
    """Everything one rollout step produced, for every sample of the batch."""

    step: int
    frames: torch.Tensor  # [B, H, W, 3] uint8
    latents: torch.Tensor  # [B, tokens, C] float32
    # [B, traj_len, 3] physical, relative to the current frame: TrajDiT's prediction ([B, 0, 3]: a
    # driven step that ran no trajectory branch)
    trajectory: torch.Tensor
    warmup: torch.Tensor  # [B] W_s used
    theta: torch.Tensor  # [B] theta_s used
    beta: torch.Tensor  # [B] beta_s of this step (seeds the next one)
    records: dict[str, BranchRecord]
    gate: Gate
    timings: dict[str, float] = field(default_factory=dict)
    network_calls: dict[str, int] = field(default_factory=dict)
    # error_control: per branch [B] the tolerance this step used (its own ``theta_s``)
    tolerance: dict[str, torch.Tensor] = field(default_factory=dict)
    grids: dict[str, torch.Tensor] = field(default_factory=dict)  # per branch the time grid [K + 1]
    plan: torch.Tensor | None = None  # [B, traj_len, 3] physical: a driven step's plan (its first pose executed)

    @property
    def batch(self) -> int:
        return self.frames.shape[0]

    def evaluations(self, branch: str) -> torch.Tensor:
        """Network evaluations (computed steps) per sample of one branch (0 for a branch that did
        not run)."""
        if branch not in self.records:
            return torch.zeros(self.batch, dtype=torch.int64)
        return self.records[branch].compute

    @property
    def probed(self) -> bool:
        """Whether either branch made partial calls (probes) this step."""
        return any(bool(self.probes(b).any()) for b in self.records)

    def probes(self, branch: str) -> torch.Tensor:
        """Partial calls (probes: a fraction of an evaluation each) per sample of one branch."""
        if branch not in self.records:
            return torch.zeros(self.batch, dtype=torch.int64)
        return self.records[branch].probe_count

    def gate_triggers(self) -> torch.Tensor:
        """Per sample: steps where the gate fired (the trajectory's flags that the gate forwards)."""
        traj = self.records.get("trajectory")
        force = None if traj is None else gate_force(self.gate, traj)
        if force is None:
            return torch.zeros(self.batch, dtype=torch.int64)
        return force.sum(0)

    def seed_states(self) -> list[SeedState]:
        v = self.records["vision"].summaries()
        traj = self.records.get("trajectory")
        t = [None] * len(v) if traj is None else traj.summaries()
        return [SeedState(trajectory=a, vision=b) for a, b in zip(t, v)]


def tolerance_from_seeds(seeds: Sequence[SeedState | None]) -> dict[str, torch.Tensor]:
    """error_control's seeded tolerance per branch [B] (NaN where a sample has none)."""
    if all(s is None or s.vision.tolerance is None for s in seeds):
        return {}
    out = {}
    for b in BRANCHES:
        vals = [
            float("nan")
            if s is None or getattr(s, b) is None or getattr(s, b).tolerance is None
            else getattr(s, b).tolerance
            for s in seeds
        ]
        out[b] = torch.tensor(vals, dtype=torch.float64)
    return out


def seeded_tolerance(config: DiskConfig, seeded: dict[str, torch.Tensor], batch: int) -> dict[str, torch.Tensor]:
    """error_control: each branch's tolerance of this step per sample, the seeded one where there is
    one, else ``threshold`` (or the policy's default); empty for the other policies."""
    if config.policy != "error_control":
        return {}
    base = resolve(config).threshold
    assert base is not None
    out = {}
    for b in BRANCHES:
        t = torch.full((batch,), float(base), dtype=torch.float64)
        got = seeded.get(b)
        if got is not None and got.shape[0] == batch:
            t = torch.where(torch.isnan(got), t, got)
        out[b] = t
    return out


def _network_calls(outs: dict[str, Sampled]) -> dict[str, int]:
    """Network calls per branch, then the partial calls (``<branch>_probe``) of each branch that probed."""
    probes = {f"{b}_probe": o.probe_calls for b, o in outs.items() if o.probe_calls}
    return {b: o.calls for b, o in outs.items()} | probes


class RolloutEngine:
    """Runs DISK rollouts of one world model. Transport-free; see the module docstring."""

    def __init__(self, model: WorldModel, networks: Networks | None = None) -> None:
        self.model = model
        self.networks = networks if networks is not None else LocalNetworks(model)
        self.device = model.device
        self._grids: dict[tuple[int, int], torch.Tensor] = {}

    def grid(self, steps: int, tokens: int) -> torch.Tensor:
        key = (steps, tokens)
        if key not in self._grids:
            self._grids[key] = self.model.time_grid(steps, tokens)
        return self._grids[key]

    # -- starting a rollout ---------------------------------------------------------------------
    def start(
        self,
        frames: torch.Tensor,
        poses: torch.Tensor,
        seeds: Sequence[int],
        seed_states: Sequence[SeedState | None] | None = None,
        start_step: int = 0,
    ) -> RolloutState:
        """A rollout state from a context: ``frames`` uint8 [B, T, H, W, 3] and ``poses`` float
        [B, T, 3] (the ego motion into each frame), one noise seed per sample and, to continue a
        session, the last summaries per sample."""
        b = self._check_context(frames, poses, seeds)
        h, w = self.model.codec.image_size
        t = self.model.context_frames
        x = frames.to(self.device).reshape(b * t, h, w, 3).permute(0, 3, 1, 2).to(torch.float32) / 255.0
        latents = self.model.codec.encode(x).reshape(b, t, *self.model.vision_shape)
        return self.start_from_latents(latents, poses, seeds, seed_states, start_step)

    def start_from_latents(
        self,
        latents: torch.Tensor,
        poses: torch.Tensor,
        seeds: Sequence[int],
        seed_states: Sequence[SeedState | None] | None = None,
        start_step: int = 0,
    ) -> RolloutState:
        b = latents.shape[0]
        if seed_states is None:
            seed_states = [None] * b
        if len(seed_states) != b:
            raise ValueError(f"seed_states: expected {b} entries (one per sample), got {len(seed_states)}")
        return RolloutState(
            latents=latents.to(self.device, torch.float32),
            poses=poses.to(self.device, torch.float32),
            beta=beta_from_seeds(seed_states),
            seeds=[int(s) for s in seeds],
            step=start_step,
            tolerance=tolerance_from_seeds(seed_states),
        )

    def _check_context(self, frames: torch.Tensor, poses: torch.Tensor, seeds: Sequence[int]) -> int:
        h, w = self.model.codec.image_size
        t = self.model.context_frames
        if frames.dim() != 5 or tuple(frames.shape[1:]) != (t, h, w, 3):
            raise ValueError(f"frames: expected shape [B, {t}, {h}, {w}, 3], got {list(frames.shape)}")
        if frames.dtype != torch.uint8:
            raise ValueError(f"frames: expected dtype uint8, got {frames.dtype}")
        b = frames.shape[0]
        if b < 1:
            raise ValueError("frames: the batch must hold at least 1 sample")
        if tuple(poses.shape) != (b, t, 3):
            raise ValueError(f"poses: expected shape [{b}, {t}, 3], got {list(poses.shape)}")
        if not poses.is_floating_point():
            raise ValueError(f"poses: expected a float dtype, got {poses.dtype}")
        if not bool(torch.isfinite(poses).all()):
            raise ValueError("poses: must be finite (found NaN or Inf)")
        if poses.numel() and float(poses.abs().max()) > MAX_POSE_ABS:
            raise ValueError(f"poses: must be within +-{MAX_POSE_ABS:g} (m, m, deg), got {float(poses.abs().max()):g}")
        if len(seeds) != b:
            raise ValueError(f"seeds: expected {b} entries (one per sample), got {len(seeds)}")
        return b

    # -- one rollout step -----------------------------------------------------------------------
    async def astep(
        self,
        state: RolloutState,
        config: DiskConfig,
        cancelled: Callable[[], bool] | None = None,
        plan: torch.Tensor | None = None,
        predict_trajectory: bool = True,
    ) -> StepResult:
        """Run one rollout step for the whole batch and advance ``state``.

        ``plan`` [B, traj_len, 3] (physical, relative to the current frame): a driven step. Its first
        pose, not TrajDiT's, conditions VisDiT and enters the context window; with
        ``predict_trajectory`` TrajDiT still runs (its prediction is the result's ``trajectory``,
        and its flags reach the gate), without it only the vision branch runs: no gate (there are no
        trajectory flags to forward), and beta is the vision's safety ratio alone."""
        if plan is None and not predict_trajectory:
            raise ValueError("predict_trajectory: off needs a plan (the pose that conditions the vision)")
        if plan is not None and tuple(plan.shape) != (state.batch, *self.model.trajectory_shape):
            raise ValueError(f"plan: expected shape [{state.batch}, {self.model.traj_len}, 3], got {list(plan.shape)}")
        k = config.diffusion_steps
        warmup, theta = seed_parameters(config, state.beta)
        # error_control's tolerance stands where DISK's theta_s stands, seeded per branch
        tol = seeded_tolerance(config, state.tolerance, state.batch)
        timings: dict[str, float] = {}
        t_start = time.perf_counter()
        grids = {"trajectory": self.grid(k, self.model.traj_len), "vision": self.grid(k, self.model.codec.tokens)}
        cond, timings["mst_s"] = await self._condition(state)

        # -- trajectory branch
        traj_out: Sampled | None = None
        if predict_trajectory:
            sampling = BranchSampling("trajectory", config, warmup, tol.get("trajectory", theta), grids["trajectory"])
            traj_out, timings["trajectory_s"] = await self._sample(sampling, state, cond, None, cancelled)

        # -- vision branch, conditioned on the first pose (predicted, or the plan's), gated by the
        # trajectory where it ran
        pose = self._lead_pose(plan, traj_out)
        gated = config.policy == "disk" and traj_out is not None
        force = gate_force(config.gate, traj_out.record) if gated and traj_out is not None else None
        sampling = BranchSampling("vision", config, warmup, tol.get("vision", theta), grids["vision"], force)
        vis_out, timings["vision_s"] = await self._sample(sampling, state, cond, pose, cancelled)

        # -- decode the frame
        frames, timings["decode_s"] = await self._decode(vis_out.x)
        timings["controller_s"] = vis_out.controller_s + (0.0 if traj_out is None else traj_out.controller_s)

        # -- summaries, seeding and the sliding window
        outs = {"vision": vis_out} if traj_out is None else {"trajectory": traj_out, "vision": vis_out}
        records = {b: o.record for b, o in outs.items()}
        beta = vis_out.record.safety_ratio() if traj_out is None else cross_modal_beta(traj_out.record, vis_out.record)
        physical = None if traj_out is None else self.model.denormalize_trajectory(traj_out.x)
        motion = plan[:, 0, :].to(self.device) if plan is not None else cast(torch.Tensor, physical)[:, 0, :]
        state.latents = torch.cat((state.latents[:, 1:], vis_out.x.unsqueeze(1)), dim=1)
        state.poses = torch.cat((state.poses[:, 1:], motion.unsqueeze(1).to(state.poses.dtype)), dim=1)
        state.beta = beta
        state.tolerance = {b: r.tolerance for b, r in records.items() if r.tolerance is not None}
        result = StepResult(
            step=state.step,
            frames=frames,
            latents=vis_out.x.detach().cpu(),
            trajectory=torch.zeros(state.batch, 0, 3) if physical is None else physical.detach().cpu(),
            warmup=warmup,
            theta=theta,
            beta=beta,
            records=records,
            gate=config.gate if gated else "none",
            network_calls=_network_calls(outs),
            tolerance={b: v for b, v in tol.items() if b in records},
            grids={b: g for b, g in grids.items() if b in records},
            plan=None if plan is None else plan.detach().cpu().to(torch.float32),
        )
        state.step += 1
        timings["total_s"] = time.perf_counter() - t_start
        result.timings = timings
        return result

    async def _condition(self, state: RolloutState) -> tuple[Cond, float]:
        """The MST over the context window, and its time."""
        _sync(self.device)
        t0 = time.perf_counter()
        cond = await self.networks.condition(state.latents, state.poses)
        _sync(self.device)
        return cond, time.perf_counter() - t0

    async def _sample(
        self, sampling: BranchSampling, state: RolloutState, cond: Cond, pose: torch.Tensor | None, cancelled: _Cancel
    ) -> tuple[Sampled, float]:
        """One branch sampled from the batch's seeded initial noise of this step, and its time."""
        branch = sampling.branch
        shape = self.model.trajectory_shape if branch == "trajectory" else self.model.vision_shape
        x = torch.stack([initial_noise(s, state.step, branch, shape) for s in state.seeds]).to(self.device)
        t0 = time.perf_counter()
        out = await self.networks.sample(sampling, x, cond, pose, cancelled=cancelled)
        _sync(self.device)
        return out, time.perf_counter() - t0

    def _lead_pose(self, plan: torch.Tensor | None, traj_out: Sampled | None) -> torch.Tensor:
        """The first pose [B, 3] (normalized) that conditions the vision: the plan's, else TrajDiT's."""
        if plan is not None:
            return self.model.normalize_trajectory(plan.to(self.device, torch.float32))[:, 0, :].contiguous()
        assert traj_out is not None
        return traj_out.x[:, 0, :].contiguous()

    async def _decode(self, latents: torch.Tensor) -> tuple[torch.Tensor, float]:
        """The frames [B, H, W, 3] uint8 (on the CPU) of the vision's latents, and their time."""
        t0 = time.perf_counter()
        img = await self.networks.decode(latents)
        frames = (img.clamp(0, 1) * 255.0).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous().cpu()
        return frames, time.perf_counter() - t0

    def step(self, state: RolloutState, config: DiskConfig) -> StepResult:
        return run_sync(self.astep(state, config))

    def run(self, state: RolloutState, config: DiskConfig, steps: int) -> list[StepResult]:
        """``steps`` rollout steps of the embedded engine."""
        return [self.step(state, config) for _ in range(steps)]


__all__ = [
    "BRANCHES",
    "BranchSampling",
    "LocalNetworks",
    "Networks",
    "RolloutEngine",
    "RolloutState",
    "Sampled",
    "StepResult",
    "initial_noise",
    "run_sync",
]
