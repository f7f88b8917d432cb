"""The sampler: Epona's grid, plain Euler equality, uniform = coarse Euler, sub-batches, and the
error against the analytic backend's exact answer."""

import math

import pytest
import torch

from conftest import synthetic_context
from disk.models.base import gather_cond
from disk.models.schedule import shift_mu, time_grid
from disk.orchestration import BranchController, euler_sample, run_sync, sample_branch
from disk.orchestration.controller import uniform_compute_steps
from disk.orchestration.rollout import initial_noise
from disk.orchestration.sampler import Cancelled
from disk_client.protocol import DiskConfig


def test_time_grid_endpoints_and_shift():
    g = time_grid(100, 128)
    assert g.dtype == torch.float64 and g.numel() == 101
    assert float(g[0]) == 0.0 and float(g[-1]) == 1.0
    assert bool((g[1:] > g[:-1]).all())
    assert shift_mu(256) == pytest.approx(0.5) and shift_mu(4096) == pytest.approx(1.15)
    # the flux shift: 1 - t_i = e^mu / (e^mu + 1/s - 1), s = 1 - i/K
    e = math.exp(shift_mu(128))
    s = 1 - 30 / 100
    assert float(g[30]) == pytest.approx(1 - e / (e + 1 / s - 1), abs=1e-12)


class _Branch:
    """One branch's network over a batch; ``sub`` gathers the conditioning of a sub-batch (as the
    engine does)."""

    def __init__(self, model, cond, kind, pose=None):
        self.model, self.cond, self.kind, self.pose = model, cond, kind, pose

    def __call__(self, x, t):
        return self.sub(x, t, None)

    def sub(self, x, t, idx):
        cond = gather_cond(self.cond, idx)
        if self.kind == "trajectory":
            return self.model.trajectory_velocity(x, t, cond)
        pose = self.pose if idx is None else self.pose[idx]
        return self.model.vision_velocity(x, t, cond, pose)


def _branch(model, cond, kind, pose=None):
    return _Branch(model, cond, kind, pose)


def _controlled(config, fn, x, grid, batch):
    w = torch.full((batch,), config.warmup)
    th = torch.full((batch,), config.theta, dtype=torch.float64)
    ctrl = BranchController(config, w, th, batch)
    calls = []

    async def evaluate(xs, t, idx):
        calls.append(xs.shape[0])
        return fn.sub(xs, t, idx)

    out = run_sync(sample_branch(ctrl, evaluate, x, grid))
    return out, ctrl, calls


@pytest.fixture
def setup(analytic):
    frames, poses = synthetic_context(analytic, batch=3)
    x = analytic.codec.encode(frames.reshape(-1, *frames.shape[2:]).permute(0, 3, 1, 2).float() / 255)
    latents = x.reshape(3, analytic.context_frames, *analytic.vision_shape)
    cond = analytic.condition(latents, poses)
    return cond


@pytest.mark.parametrize("kind", ["trajectory", "vision"])
def test_policy_none_is_plain_euler_bit_for_bit(analytic, setup, kind):
    cond = setup
    pose = torch.tensor([[0.1, 0.0, 0.05]] * 3)
    fn = _branch(analytic, cond, kind, pose)
    shape = analytic.trajectory_shape if kind == "trajectory" else analytic.vision_shape
    x0 = torch.stack([initial_noise(s, 0, kind, shape) for s in range(3)])
    grid = time_grid(100, shape[0])
    ref = euler_sample(fn, x0, grid)
    out, ctrl, calls = _controlled(DiskConfig(policy="none"), fn, x0, grid, 3)
    assert torch.equal(out, ref)
    assert calls == [3] * 100


def test_uniform_equals_euler_on_the_coarse_grid(analytic, setup):
    cond = setup
    fn = _branch(analytic, cond, "trajectory")
    x0 = torch.stack([initial_noise(s, 0, "trajectory", analytic.trajectory_shape) for s in range(3)])
    grid = time_grid(100, analytic.traj_len)
    for n in (10, 25, 50):
        out, ctrl, calls = _controlled(DiskConfig(policy="uniform", uniform_steps=n), fn, x0, grid, 3)
        coarse = grid[uniform_compute_steps(100, n) + [100]]
        ref = euler_sample(fn, x0, coarse)
        assert len(calls) == n
        assert torch.allclose(out, ref, atol=1e-5, rtol=0), (n, float((out - ref).abs().max()))
        # and the coarse grid of K/N-aligned steps is Epona's own N-step grid
        assert torch.allclose(coarse, time_grid(n, analytic.traj_len), atol=1e-12)


def test_sub_batch_evaluation_equals_per_sample_runs(analytic, setup):
    cond = setup
    grid = time_grid(100, analytic.traj_len)
    config = DiskConfig()
    x0 = torch.stack([initial_noise(s, 0, "trajectory", analytic.trajectory_shape) for s in range(3)])
    out, ctrl, calls = _controlled(config, _branch(analytic, cond, "trajectory"), x0, grid, 3)
    assert len(calls) < 100 and min(calls) >= 1  # some steps skipped, no empty calls
    for b in range(3):
        one = {k: v[b : b + 1] for k, v in cond.items()}
        o1, c1, _ = _controlled(config, _branch(analytic, one, "trajectory"), x0[b : b + 1], grid, 1)
        assert torch.equal(c1.record().decisions[:, 0], ctrl.record().decisions[:, b])
        assert torch.equal(c1.record().diffs[:, 0], ctrl.record().diffs[:, b])
        assert torch.equal(o1[0], out[b])


def _error(model, cond, config, k, pose):
    x0 = torch.stack([initial_noise(s, 0, "vision", model.vision_shape) for s in range(3)])
    grid = time_grid(k, model.codec.tokens)
    fn = _branch(model, cond, "vision", pose)
    out, ctrl, _ = _controlled(config, fn, x0, grid, 3)
    exact = model.exact_vision(x0, cond, pose)
    return float((out - exact).abs().mean()), ctrl


def test_analytic_error_shrinks_with_k_and_disk_stays_within_bound(analytic, setup):
    cond = setup
    pose = torch.tensor([[0.1, 0.0, 0.05]] * 3)
    errs = [_error(analytic, cond, DiskConfig(policy="none", diffusion_steps=k, warmup=min(3, k)), k, pose)[0]
            for k in (10, 25, 50, 100, 200)]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    # first-order method: halving the step size roughly halves the error
    assert errs[3] / errs[4] > 1.5
    disk_err, ctrl = _error(analytic, cond, DiskConfig(), 100, pose)
    computed = int(ctrl.record().decisions.sum()) / 3
    assert computed < 80  # DISK saves evaluations on this smooth field
    # the stated bound: DISK at K=100 is at most 3x the error of full compute at K=100, and better
    # than full compute at K=10
    assert disk_err <= 3 * errs[3], (disk_err, errs[3])
    assert disk_err < errs[0]


def test_cancellation_between_diffusion_steps(analytic, setup):
    cond = setup
    grid = time_grid(100, analytic.traj_len)
    config = DiskConfig(policy="none")
    ctrl = BranchController(config, torch.full((3,), 3), torch.full((3,), 0.01, dtype=torch.float64), 3)
    n = []

    async def evaluate(x, t, idx):
        n.append(1)
        return analytic.trajectory_velocity(x, t, cond)

    x0 = torch.zeros(3, *analytic.trajectory_shape)
    with pytest.raises(Cancelled):
        run_sync(sample_branch(ctrl, evaluate, x0, grid, cancelled=lambda: len(n) >= 7))
    assert len(n) == 7


@pytest.fixture(scope="module")
def tiny():
    from disk.models import load_world_model

    return load_world_model("tiny").model


def _tiny_cond(tiny, batch):
    frames, poses = synthetic_context(tiny, batch=batch)
    x = tiny.codec.encode(frames.reshape(-1, *frames.shape[2:]).permute(0, 3, 1, 2).float() / 255)
    return tiny.condition(x.reshape(batch, tiny.context_frames, *tiny.vision_shape), poses)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["trajectory", "vision"])
def test_policy_none_is_plain_euler_bit_for_bit_on_the_tiny_model(tiny, kind):
    cond = _tiny_cond(tiny, 2)
    pose = torch.tensor([[0.1, 0.0, 0.05], [-0.2, 0.1, 0.0]])
    fn = _branch(tiny, cond, kind, pose)
    shape = tiny.trajectory_shape if kind == "trajectory" else tiny.vision_shape
    x0 = torch.stack([initial_noise(s, 0, kind, shape) for s in range(2)])
    grid = time_grid(30, shape[0])
    ref = euler_sample(fn, x0, grid)
    out, _, calls = _controlled(DiskConfig(policy="none", diffusion_steps=30), fn, x0, grid, 2)
    assert torch.equal(out, ref)


@pytest.mark.slow
def test_sub_batch_equals_per_sample_runs_on_the_tiny_model(tiny):
    cond = _tiny_cond(tiny, 3)
    pose = torch.tensor([[0.1, 0.0, 0.05], [-0.2, 0.1, 0.0], [0.0, -0.1, 0.1]])
    grid = time_grid(40, tiny.codec.tokens)
    config = DiskConfig(diffusion_steps=40, theta=0.05)
    x0 = torch.stack([initial_noise(s, 0, "vision", tiny.vision_shape) for s in range(3)])
    out, ctrl, calls = _controlled(config, _branch(tiny, cond, "vision", pose), x0, grid, 3)
    assert len(calls) < 40
    for b in range(3):
        one = gather_cond(cond, torch.tensor([b]))
        o1, c1, _ = _controlled(config, _branch(tiny, one, "vision", pose[b : b + 1]), x0[b : b + 1], grid, 1)
        assert torch.equal(c1.record().decisions[:, 0], ctrl.record().decisions[:, b])
        assert torch.allclose(o1[0], out[b], atol=1e-5)
