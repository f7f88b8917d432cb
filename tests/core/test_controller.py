"""The controller against the contract, on hand-made diff sequences.

``reference`` below is an independent, plain-Python reading of ``disk-algorithm.md`` (one sample,
diffs given from outside); the batched tensor controller must agree with it everywhere.
"""

import math
import random

import numpy as np
import pytest
import torch

from disk.orchestration.controller import (
    BranchController,
    cross_modal_beta,
    seed_parameters,
    uniform_compute_steps,
)
from disk_client.protocol import DiskConfig


def reference(diffs, W, theta, C, eps, force=None):
    """The contract, literally: returns (decisions, sigma) for one sample."""
    cs, pending = 0, "compute"
    dec, sig = [], []
    for i, _ in enumerate(diffs):
        sigma = (i < W) or (cs == C) or (i >= 1 and diffs[i - 1] <= eps)
        m = "compute" if sigma else pending
        if force is not None and force[i]:
            m = "compute"
        cs = 0 if m == "compute" else cs + 1
        if i >= 2:
            delta = abs((diffs[i] + diffs[i - 2]) / 2 - diffs[i - 1])
            pending = "skip" if (delta <= theta * diffs[i - 1] and cs < C) else "compute"
        else:
            pending = "compute"
        dec.append(m)
        sig.append(sigma)
    return dec, sig


def run_controller(diffs, W=3, theta=0.01, C=4, eps=1e-6, force=None, **cfg):
    """The tensor controller on one or several samples of given diff sequences [B][K]."""
    batch = len(diffs)
    k = len(diffs[0])
    config = DiskConfig(diffusion_steps=k, warmup=W, theta=theta, max_skips=C, eps=eps, **cfg)
    ctrl = BranchController(
        config, torch.full((batch,), W), torch.full((batch,), theta, dtype=torch.float64), batch
    )
    d = torch.tensor(diffs, dtype=torch.float32).T  # [K, B]
    for i in range(k):
        ctrl.decide(i, None if force is None else torch.tensor(force[i]))
        ctrl.observe_diff(i, d[i])
    return ctrl.record()


def as_words(rec, b=0):
    return ["compute" if m else "skip" for m in rec.decisions[:, b].tolist()]


def f32(xs):
    return [float(torch.tensor(x, dtype=torch.float32)) for x in xs]


def test_warmup_forces_compute_and_sets_sigma():
    diffs = f32([1.0 - 0.01 * i for i in range(12)])  # affine: always smooth
    rec = run_controller([diffs], W=5)
    assert as_words(rec)[:5] == ["compute"] * 5
    assert rec.safety[:5, 0].all() and not rec.safety[5, 0]
    assert as_words(rec)[5] == "skip"


def test_affine_diffs_skip_up_to_cap_then_cap_guard_fires():
    diffs = f32([1.0 - 0.01 * i for i in range(20)])
    rec = run_controller([diffs], W=3, C=4)
    words = as_words(rec)
    # C C C | S S S S | C (cap) | S S S S | C (cap) | ...
    assert words[:3] == ["compute"] * 3
    assert words[3:7] == ["skip"] * 4
    assert words[7] == "compute" and bool(rec.safety[7, 0])  # consecutive_skips == C_max
    assert words[8:12] == ["skip"] * 4 and words[12] == "compute"
    assert words == reference(diffs, 3, 0.01, 4, 1e-6)[0]


def test_max_skips_zero_never_skips():
    diffs = f32([1.0] * 10)
    rec = run_controller([diffs], W=0, C=0)
    assert rec.decisions.all() and rec.safety.all()


def test_stall_guard_forces_compute_after_tiny_diff():
    diffs = f32([1.0 - 0.01 * i for i in range(10)])
    diffs[5] = 0.0  # d_5 <= eps
    rec = run_controller([diffs], W=3, eps=1e-6)
    assert bool(rec.safety[6, 0])  # sigma_6 from d_5
    assert as_words(rec)[6] == "compute"
    assert as_words(rec) == reference(diffs, 3, 0.01, 4, 1e-6)[0]


def test_stall_threshold_is_inclusive():
    diffs = f32([1.0, 1.0, 1.0, 1e-3, 1.0])
    rec = run_controller([diffs], W=0, eps=float(torch.tensor(1e-3, dtype=torch.float32)))
    assert bool(rec.safety[4, 0])


def test_curvature_kink_blocks_skip():
    # smooth, then a kink: Delta = |(d_i + d_{i-2})/2 - d_{i-1}| is large at the kink
    diffs = f32([1.0, 0.99, 0.98, 0.97, 0.5, 0.49, 0.48, 0.47, 0.46])
    rec = run_controller([diffs], W=3, theta=0.01)
    words = as_words(rec)
    assert words[3] == "skip"  # decided after step 2 (smooth)
    assert words[5] == "compute"  # the kink at step 4 sets pending = compute for step 5
    assert not rec.safety[5, 0]  # ... by the smoothness test, not by a guard
    assert words == reference(diffs, 3, 0.01, 4, 1e-6)[0]


def test_smoothness_threshold_is_relative_and_inclusive():
    # Delta_2 = |(d2 + d0)/2 - d1| = 0.25 and theta * d1 = 0.25 * 1.0: exactly at the boundary
    diffs = [1.0, 1.0, 1.5, 1.0]
    rec = run_controller([diffs], W=0, theta=0.25)
    assert as_words(rec)[3] == "skip"
    rec = run_controller([diffs], W=0, theta=0.2499)
    assert as_words(rec)[3] == "compute"


def test_gate_forces_vision_compute_without_touching_its_sigma():
    diffs = f32([1.0 - 0.01 * i for i in range(12)])
    force = [False] * 12
    force[4] = True  # the trajectory's sigma fires at step 4
    plain = run_controller([diffs], W=3)
    gated = run_controller([diffs], W=3, force=[[f] for f in force])
    assert as_words(plain)[4] == "skip" and as_words(gated)[4] == "compute"
    assert bool(gated.forced[4, 0]) and int(gated.forced.sum()) == 1
    assert torch.equal(gated.safety[:5], plain.safety[:5])
    assert not gated.safety[4, 0]
    assert as_words(gated) == reference(diffs, 3, 0.01, 4, 1e-6, force)[0]
    # gate-forced computes are not counted in the safety ratio
    s = gated.summaries()[0]
    assert s.safety_ratio == sum(reference(diffs, 3, 0.01, 4, 1e-6, force)[1]) / 12
    assert s.compute + s.skip == 12


def test_batched_controller_matches_reference_per_sample():
    rng = random.Random(7)
    for trial in range(20):
        k = rng.randint(3, 60)
        batch = rng.randint(1, 6)
        W, C = rng.randint(0, 5), rng.randint(0, 6)
        theta = rng.choice([0.005, 0.01, 0.05, 0.2])
        eps = rng.choice([0.0, 1e-6, 1e-2])
        seqs = []
        for _ in range(batch):
            base = rng.uniform(0.1, 1.0)
            slope = rng.uniform(-0.02, 0.0)
            seq = [max(0.0, base + slope * i + rng.gauss(0, rng.choice([0.0, 1e-4, 1e-2]))) for i in range(k)]
            if rng.random() < 0.3:
                seq[rng.randrange(k)] = 0.0
            seqs.append(f32(seq))
        force_b = [[rng.random() < 0.1 for _ in range(batch)] for _ in range(k)]
        rec = run_controller(seqs, W=W, theta=theta, C=C, eps=eps, force=force_b)
        for b in range(batch):
            want_dec, want_sig = reference(seqs[b], W, theta, C, eps, [f[b] for f in force_b])
            assert as_words(rec, b) == want_dec, (trial, b)
            assert rec.safety[:, b].tolist() == want_sig, (trial, b)


def test_policy_none_and_uniform_decisions():
    diffs = f32([1.0 - 0.01 * i for i in range(20)])
    none = run_controller([diffs], policy="none")
    assert none.decisions.all()
    uni = run_controller([diffs], policy="uniform", uniform_steps=5)
    assert [i for i, m in enumerate(uni.decisions[:, 0].tolist()) if m] == [0, 4, 8, 12, 16]
    assert uniform_compute_steps(100, 30)[:4] == [0, 3, 6, 10]
    assert len(uniform_compute_steps(100, 37)) == 37
    with pytest.raises(ValueError, match="uniform_steps"):
        uniform_compute_steps(10, 11)


def test_seeding_formulas():
    config = DiskConfig(diffusion_steps=100, warmup=3, theta=0.01, gamma=0.5, lambda_=1.0)
    beta = torch.tensor([0.0, 0.03, 0.3, 1.0], dtype=torch.float64)
    w, th = seed_parameters(config, beta)
    assert w.tolist() == [3, 3, 15, 50]  # max(W, floor(gamma * beta * K))
    assert th.tolist() == [0.01 * (1 + 1.0 * b) for b in beta.tolist()]
    for b in beta.tolist():
        assert int(w[beta.tolist().index(b)]) == max(3, math.floor(0.5 * b * 100))


def test_cross_modal_beta_is_max_of_safety_ratios():
    diffs = f32([1.0 - 0.01 * i for i in range(10)])
    a = run_controller([diffs], W=2)
    b = run_controller([diffs], W=6)
    assert float(cross_modal_beta(a, b)[0]) == max(a.summaries()[0].safety_ratio, b.summaries()[0].safety_ratio)
    assert float(cross_modal_beta(a, b)[0]) == b.summaries()[0].safety_ratio


def test_config_validation_names_field_and_limit():
    with pytest.raises(ValueError, match="theta"):
        DiskConfig(theta=-1)
    with pytest.raises(ValueError, match="uniform_steps\n.*must be <= diffusion_steps"):
        DiskConfig(diffusion_steps=10, uniform_steps=11)
    with pytest.raises(ValueError, match="warmup"):
        DiskConfig(warmup=1001)
    # W is at most K; the default W = 3 stands for min(3, K) (every step a warm-up step either way)
    with pytest.raises(ValueError, match="warmup\n.*must be <= diffusion_steps \\(10\\)"):
        DiskConfig(diffusion_steps=10, warmup=11)
    assert DiskConfig(diffusion_steps=2).warmup == 2 and DiskConfig(diffusion_steps=10, warmup=10).warmup == 10
    with pytest.raises(ValueError, match="policy"):
        DiskConfig(policy="fast")
    with pytest.raises(ValueError, match="eps"):
        DiskConfig(eps=float("nan"))
    assert DiskConfig.model_validate({"lambda": 2.0}).lambda_ == 2.0


@pytest.mark.parametrize("reuse", ["hold", "linear"])
def test_reuse_forms_the_skipped_velocity(reuse):
    """On a velocity linear in t (u = a + b t), ``linear`` reuse reproduces the skipped evaluation;
    ``hold`` returns the last computed one; with fewer than two evaluations linear holds."""
    config = DiskConfig(diffusion_steps=6, reuse=reuse)
    batch = 2
    ctrl = BranchController(config, torch.zeros(batch), torch.full((batch,), 0.01, dtype=torch.float64), batch)
    a, b = torch.tensor([[1.0, -2.0], [0.5, 3.0]]), torch.tensor([[2.0, 1.0], [-1.0, 0.25]])
    times = [0.0, 0.1, 0.25, 0.4, 0.6, 0.8]
    # sample 0 computes at 0.0 and 0.1 then skips; sample 1 computes only at 0.0 then skips
    plan = [[True, True], [True, False], [False, False], [False, True], [False, False], [False, False]]
    last = {0: None, 1: None}
    for i, (t, m) in enumerate(zip(times, plan)):
        mask = np.array(m)
        idx = torch.from_numpy(np.flatnonzero(mask))
        exact = a + b * t
        u = ctrl.velocity(t, mask, idx, exact[idx] if len(idx) else None)
        for s in range(batch):
            if m[s]:
                assert torch.equal(u[s], exact[s])
                last[s] = (last[s] or []) + [exact[s]]
            elif reuse == "hold" or len(last[s]) < 2:
                assert torch.equal(u[s], last[s][-1])
            else:
                assert torch.allclose(u[s], exact[s], atol=1e-6), (i, s)


def test_sigma_parts_and_smooth_test_are_recorded():
    # affine diffs: the test passes at every i >= 2, so skips run up to the cap, which ends them
    diffs = [1.0 - 0.01 * i for i in range(20)]
    rec = run_controller([diffs], W=3, C=4)
    parts = rec.parts
    assert torch.equal(parts["warmup"] | parts["cap"] | parts["stall"], rec.safety)
    assert parts["warmup"][:3, 0].all() and not parts["warmup"][3:, 0].any()
    assert not parts["stall"].any()
    cap_steps = torch.nonzero(parts["cap"][:, 0]).flatten().tolist()
    assert cap_steps and all(rec.decisions[i, 0] for i in cap_steps)
    assert rec.smooth[2:, 0].all() and not rec.smooth[:2, 0].any()
    # a stall part after a zero diff
    stalled = run_controller([[1.0, 1.0, 0.0, 1.0, 1.0, 1.0]], W=0, C=4)
    assert stalled.parts["stall"][:, 0].tolist() == [False, False, False, True, False, False]


def test_gate_force_forwards_only_the_named_parts():
    from disk.orchestration.controller import GATE_FLAGS, gate_force

    diffs = [[1.0 - 0.01 * i for i in range(30)], [1.0, 1.0, 0.0] + [1.0 - 0.02 * i for i in range(27)]]
    rec = run_controller(diffs, W=3, C=4)
    assert gate_force("none", rec) is None
    assert gate_force("trajectory_to_vision", rec) is rec.safety  # the paper's gate: sigma as it is
    assert torch.equal(gate_force("trajectory_to_vision_cap", rec), rec.parts["cap"])
    assert torch.equal(gate_force("trajectory_to_vision_warmup_stall", rec), rec.parts["warmup"] | rec.parts["stall"])
    assert set(GATE_FLAGS) == set(__import__("typing").get_args(__import__("disk_client.protocol", fromlist=["Gate"]).Gate))
