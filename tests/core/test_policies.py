"""The step policies beside DISK (disk.orchestration.policies) and the reuse rules: each policy's rule,
its budget, its trace and replay, its calibration, and the errors of settings a policy does not take."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from disk.models import load_world_model
from disk.models.schedule import time_grid
from disk.orchestration import BranchController, RolloutEngine, run_sync, sample_branch
from disk.orchestration.calibration import BranchCalibration, Calibration, load_calibration, packaged_path
from disk.orchestration.controller import BranchRecord
from disk.orchestration.policies import place_steps, resolve
from disk.orchestration.trace import build_trace, replay_trace
from disk.world import make_scenes, split_seeds, stacked_context
from disk_client.protocol import DiskConfig, RolloutRequest, SeedState


def _ctrl(config: DiskConfig, batch: int = 1, grid=None, calibration=None, theta: float = 0.01):
    k = config.diffusion_steps
    grid = time_grid(k, 64) if grid is None else grid
    return BranchController(
        config,
        torch.full((batch,), 3),
        torch.full((batch,), theta, dtype=torch.float64),
        batch,
        grid=grid,
        calibration=calibration,
    )


def _flat_calibration(k: int = 50) -> BranchCalibration:
    t = time_grid(k, 64).tolist()[:-1]
    return BranchCalibration(
        times=t, log_norm=[0.0] * k, roughness={q: [1.0] * k for q in (0, 1, 2)}, teacache=[0.0, 0.0, 0.0, 1.0, 0.0]
    )


# -- the reuse rules ----------------------------------------------------------------------------
@pytest.mark.parametrize(("reuse", "degree"), [("hold", 0), ("linear", 1), ("taylor2", 2)])
def test_a_reuse_rule_of_order_q_is_exact_on_a_velocity_polynomial_of_degree_q(reuse, degree):
    # u(t) = sum c_j t^j, independent of x: Euler over the grid with skipped steps forecast by a rule of
    # order >= degree gives exactly what full compute gives (up to float rounding)
    coef = [0.7, -1.3, 2.1][: degree + 1]

    async def evaluate(x, t, idx):
        tt = t.to(torch.float64).reshape(-1, 1, 1)
        return sum(c * tt**j for j, c in enumerate(coef)).to(x.dtype).expand_as(x).contiguous()

    k = 30
    grid = time_grid(k, 64)
    x0 = torch.zeros(2, 4, 3)
    full = run_sync(sample_branch(_ctrl(DiskConfig(policy="none", diffusion_steps=k), 2, grid), evaluate, x0, grid))
    cal = _flat_calibration(k)

    def schedule(rule):  # 10 computed steps, the first three among them (the forecast's history)
        return DiskConfig(policy="fixed", budget=10, keep_first=3, keep_last=1, reuse=rule, diffusion_steps=k)

    ctrl = _ctrl(schedule(reuse), 2, grid, calibration=cal)
    got = run_sync(sample_branch(ctrl, evaluate, x0, grid))
    assert int(ctrl.decisions[:, 0].sum()) == 10
    assert torch.allclose(got, full, atol=1e-5), float((got - full).abs().max())
    if degree >= 1:  # and a rule of lower order is not exact: the test can fail
        low = schedule(("hold", "linear")[degree - 1])
        worse = run_sync(sample_branch(_ctrl(low, 2, grid, calibration=cal), evaluate, x0, grid))
        assert float((worse - full).abs().max()) > 1e-3


@pytest.mark.parametrize("policy", ["fixed", "error_control"])
@pytest.mark.parametrize("reuse", ["hold", "linear"])
def test_the_corrector_integrates_each_skip_run_on_the_interpolant_through_the_fresh_velocity(policy, reuse):
    # per sample u(t) = a_b sin(w_b t) + c_b, independent of x: with the corrector, a skipped step's
    # velocity is, in the end, the interpolant of the computed ones (linear: the straight line between
    # the computed steps around it; hold: the next computed one), and x_K is their Euler sum;
    # error_control's runs differ from sample to sample (the rows of a partial batch)
    a = torch.tensor([1.0, -2.0], dtype=torch.float64)
    c = torch.tensor([0.3, 0.5], dtype=torch.float64)
    w = torch.tensor([3.0, 7.0], dtype=torch.float64)

    def field(t, rows=None):
        aa, cc, ww = (a, c, w) if rows is None else (a[rows], c[rows], w[rows])
        return aa * torch.sin(ww * t) + cc

    async def evaluate(x, t, idx):
        u = field(t.to(torch.float64), idx)
        return u.reshape(-1, 1, 1).to(x.dtype).expand_as(x).contiguous()

    k = 30
    grid = time_grid(k, 64)
    g = grid.to(torch.float64).numpy()
    x0 = torch.zeros(2, 4, 3)
    tol = 0.2
    extra = {"budget": 10} if policy == "fixed" else {"threshold": tol}

    def config(corrector: bool) -> DiskConfig:
        return DiskConfig(
            policy=policy, keep_first=3, keep_last=1, reuse=reuse, diffusion_steps=k, corrector=corrector, **extra
        )

    ctrl = _ctrl(config(True), 2, grid, calibration=_flat_calibration(k), theta=tol)
    got = run_sync(sample_branch(ctrl, evaluate, x0, grid))
    d = ctrl.decisions
    assert (~d).sum() >= 10  # it skipped
    if policy == "error_control":
        assert (d[:, 0] != d[:, 1]).any()  # rows computed apart
    for b in range(2):
        tc = g[:-1][d[:, b]]
        vc = field(torch.from_numpy(tc), torch.tensor([b] * len(tc))).numpy()
        if reuse == "linear":
            u = np.interp(g[:-1], tc, vc)
        else:
            u = vc[np.searchsorted(tc, g[:-1], side="left")]
        want = float(np.sum(np.diff(g) * u))
        assert abs(float(got[b, 0, 0]) - want) < 1e-5, (b, float(got[b, 0, 0]), want)
    plain = run_sync(
        sample_branch(_ctrl(config(False), 2, grid, calibration=_flat_calibration(k), theta=tol), evaluate, x0, grid)
    )
    assert float((plain - got).abs().max()) > 1e-3  # the corrector changed the result: the test can fail
    # the trace says whether it was on (a DISK trace keeps the contract's keys unless it is on)
    assert config(True).trace_config()["corrector"] is True and config(False).trace_config()["corrector"] is False
    assert "corrector" not in DiskConfig().trace_config() and DiskConfig(corrector=True).trace_config()["corrector"]
    assert DiskConfig(policy=policy).corrector  # on by default for fixed and error_control


# -- fixed ---------------------------------------------------------------------------------------
def test_place_steps_spends_exactly_the_budget_and_keeps_the_ends():
    times = time_grid(100, 64).numpy()[:-1]
    dens = np.ones(100)
    dens[60:70] = 50.0
    mask = place_steps(times, dens, 20, 2, 3)
    assert int(mask.sum()) == 20
    assert mask[:2].all() and mask[-3:].all()
    assert int(mask[60:70].sum()) >= 5  # the dense stretch gets its share
    with pytest.raises(ValueError, match="budget"):
        place_steps(times, dens, 4, 2, 3)


def test_fixed_computes_its_budget_on_every_sample_and_the_default_needs_no_setting():
    k = 50
    cal = _flat_calibration(k)
    ctrl = _ctrl(DiskConfig(policy="fixed", budget=12, diffusion_steps=k), 3, calibration=cal)
    x = torch.zeros(3, 2)
    for i in range(k):
        m = ctrl.decide(i)
        t = float(ctrl.times[i])
        ctrl.velocity(t, m, torch.from_numpy(np.flatnonzero(m)), torch.ones(int(m.sum()), 2) if m.any() else None)
        ctrl.observe(i, x, x)
    assert ctrl.decisions.sum(0).tolist() == [12, 12, 12]
    # policy fixed alone: its default budget (30 of K = 100, scaled) and keeps
    s = resolve(DiskConfig(policy="fixed", diffusion_steps=k))
    assert (s.budget, s.keep_first, s.keep_last) == (15, 1, 2)


def test_a_calibrated_policy_without_a_calibration_is_refused_clearly():
    with pytest.raises(ValueError, match="disk calibrate --policy magcache"):
        _ctrl(DiskConfig(policy="magcache", diffusion_steps=20), calibration=None)


# -- error_control -------------------------------------------------------------------------------
def _sample_field(config: DiskConfig, theta: float, batch: int = 2):
    """Sample a smooth, t-dependent field whose curvature changes along t (an ODE with a known
    rough stretch) under ``config``."""

    async def evaluate(x, t, idx):
        tt = t.to(torch.float64).reshape(-1, 1)
        u = torch.sin(12 * tt**2) + 0.1 * x.reshape(x.shape[0], -1).to(torch.float64)
        return u.to(x.dtype).reshape(x.shape)

    k = config.diffusion_steps
    grid = time_grid(k, 64)
    ctrl = _ctrl(config, batch, grid, theta=theta)
    out = run_sync(sample_branch(ctrl, evaluate, torch.zeros(batch, 3), grid))
    return ctrl, out


def test_error_control_spends_where_its_error_estimate_says_and_tightens_with_its_tolerance():
    loose, _ = _sample_field(DiskConfig(policy="error_control", reuse="linear", diffusion_steps=100), 0.05)
    tight, _ = _sample_field(DiskConfig(policy="error_control", reuse="linear", diffusion_steps=100), 0.001)
    n_loose, n_tight = int(loose.decisions[:, 0].sum()), int(tight.decisions[:, 0].sum())
    assert n_loose < n_tight < 100
    # the first keep_first and last keep_last steps are always computed
    assert loose.decisions[:2].all() and loose.decisions[-3:].all()
    # it recorded its error estimate at computed steps (not at the first, which has no forecast)
    sig = loose.signals[:, 0]
    assert math.isnan(sig[0]) and np.isfinite(sig[loose.decisions[:, 0]][2:]).all()


def test_error_control_never_exceeds_its_budget_and_seeds_the_next_tolerance():
    for budget in (8, 15):
        for theta in (1e-6, 1e3):  # far too tight and far too loose for this budget
            ctrl, _ = _sample_field(DiskConfig(policy="error_control", budget=budget, diffusion_steps=100), theta)
            n = ctrl.decisions.sum(0)
            assert (n <= budget).all(), (budget, theta, n)
            assert ctrl.decisions[-3:].all()
            rec = ctrl.record()
            assert rec.tolerance is not None
            # too tight for the budget: the next step's tolerance is looser (too loose: tighter), within
            # the clamp of one step
            moved = float(rec.tolerance[0]) / theta
            assert (moved > 1.0) if theta < 1e-3 else (moved < 1.0)
            assert 1 / 16 - 1e-6 <= moved <= 16 + 1e-6


def test_error_control_seeds_travel_in_the_summaries_and_a_session_continues_with_them():
    m = load_world_model("analytic").model
    eng = RolloutEngine(m)
    frames = torch.zeros(2, m.context_frames, *m.codec.image_size, 3, dtype=torch.uint8)
    poses = torch.zeros(2, m.context_frames, 3)
    poses[..., 0] = 1.5
    cfg = DiskConfig(policy="error_control", budget=10, diffusion_steps=40, threshold=1e-4)
    state = eng.start(frames, poses, [1, 2])
    first = eng.step(state, cfg)
    seeds = first.seed_states()
    assert all(s.vision.tolerance is not None for s in seeds)
    # the second step of this rollout and a fresh rollout seeded from the summaries use the same tolerance
    second = eng.step(state, cfg)
    again = eng.start(frames, poses, [1, 2], seed_states=[SeedState.model_validate(s.model_dump()) for s in seeds])
    resumed = eng.step(again, cfg)
    for b in ("trajectory", "vision"):
        assert second.tolerance[b].tolist() == resumed.tolerance[b].tolist()
        assert second.tolerance[b].tolist() == [getattr(s, b).tolerance for s in seeds]
    # and the trace of both steps replays (the seeding of step 1 checked from step 0's summaries)
    report = replay_trace(build_trace(cfg, [first, second], 1))
    assert report.ok, report.mismatches[:3]


# -- the probing policies, on the tiny model -----------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    model = load_world_model("tiny").model
    seeds = split_seeds("val", 2, offset=700_000)
    scenes = make_scenes(seeds, model.codec.image_size)
    t = model.context_frames
    frames, poses = stacked_context(scenes, t - 1, t)
    return model, torch.from_numpy(frames), torch.from_numpy(poses), seeds


def _calibration_for(model, k: int) -> Calibration:
    from disk.orchestration.calibration import calibration_key

    eng = RolloutEngine(model)
    branches = {}
    for b, tokens in (("trajectory", model.traj_len), ("vision", model.codec.tokens)):
        branches[b] = _flat_calibration(k)
        branches[b].times = eng.grid(k, tokens).tolist()[:-1]
    return Calibration(model=calibration_key(model), branches=branches)


@pytest.mark.slow
@pytest.mark.parametrize(
    "settings",
    [
        {"policy": "teacache", "threshold": 0.2, "reuse": "linear"},
        {"policy": "first_block", "threshold": 0.1},
        {"policy": "magcache", "threshold": 0.05},
        {"policy": "fixed", "budget": 6, "reuse": "taylor2"},
        {"policy": "error_control", "threshold": 0.01, "reuse": "linear"},
    ],
)
def test_each_policy_runs_on_the_tiny_model_counts_its_probes_and_its_trace_replays(tiny, settings, monkeypatch):
    model, frames, poses, seeds = tiny
    k = 12
    cal = _calibration_for(model, k)
    monkeypatch.setattr("disk.orchestration.rollout.calibration_of", lambda m: cal)
    cfg = DiskConfig(diffusion_steps=k, **settings)
    eng = RolloutEngine(model)
    state = eng.start(frames, poses, seeds)
    steps = eng.run(state, cfg, 2)
    for r in steps:
        for b in ("trajectory", "vision"):
            ev = r.evaluations(b)
            assert (ev >= 1).all() and (ev <= k).all()
            probes = r.probes(b)
            if cfg.policy in ("teacache", "first_block"):
                assert probes.tolist() == [k, k]  # a probe at every step of every sample
                assert r.network_calls[f"{b}_probe"] == k
            else:
                assert probes.tolist() == [0, 0]
    for sample in (0, 1):
        report = replay_trace(build_trace(cfg, steps, sample), cal)
        assert report.ok, report.mismatches[:3]
        assert report.decisions == 2 * 2 * k
    # a tampered signal is caught by the replay (where the rule reads one)
    if cfg.policy in ("teacache", "first_block", "error_control"):
        trace = build_trace(cfg, steps, 0)
        sig = trace["steps"][0]["branches"]["vision"]["signals"]
        j = next(i for i, v in enumerate(sig) if v is not None and i > 2)
        sig[j] = 0.0 if sig[j] > 1e-3 else 1e3
        tampered = json.loads(json.dumps(trace))
        # a changed signal changes the decisions or is at a step the rule did not read; flip many
        for i in range(3, k):
            if tampered["steps"][0]["branches"]["vision"]["signals"][i] is not None:
                v = tampered["steps"][0]["branches"]["vision"]["signals"][i]
                tampered["steps"][0]["branches"]["vision"]["signals"][i] = 0.0 if v > 1e-3 else 1e3
        assert not replay_trace(tampered, cal).ok


@pytest.mark.slow
def test_first_block_skips_run_the_networks_cheap_path_not_the_reuse_rule(tiny):
    model, frames, poses, seeds = tiny
    k = 8
    eng = RolloutEngine(model)

    def run(**settings):
        return eng.step(eng.start(frames, poses, seeds), DiskConfig(diffusion_steps=k, **settings))

    # first_block told to skip all it may (step 0 computes), against holding step 0's velocity with the
    # same decisions, and against full compute
    fb = run(policy="first_block", threshold=10.0, max_run=k, keep_first=1, keep_last=0)
    hold = run(policy="uniform", uniform_steps=1)
    full = run(policy="none")
    for b in ("trajectory", "vision"):
        assert fb.records[b].decisions.sum(0).tolist() == [1, 1] == hold.records[b].decisions.sum(0).tolist()
    assert fb.probes("vision").tolist() == [k, k]
    # a skipped step's velocity is the first block's fresh output with the cached rest, not the hold
    # rule's (on the tiny model, at every step after the first, it is the farther from full compute:
    # a fresh first block beside a stale rest)
    assert not torch.equal(fb.latents, hold.latents)
    assert not torch.equal(fb.latents, full.latents)


# -- the wire -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("settings", "field"),
    [
        ({"budget": 10}, "budget"),
        ({"threshold": 0.1}, "threshold"),
        ({"policy": "fixed", "threshold": 0.1}, "threshold"),
        ({"policy": "teacache", "budget": 10}, "budget"),
        ({"policy": "none", "keep_first": 2}, "keep_first"),
        ({"policy": "fixed", "budget": 200}, "budget"),
        ({"policy": "error_control", "budget": 3, "keep_first": 2, "keep_last": 3}, "budget"),
        ({"policy": "first_block", "keep_first": 60, "keep_last": 60}, "keep_last"),
        ({"policy": "magcache", "threshold": float("nan")}, "threshold"),
        ({"reuse": "quadratic"}, "reuse"),
    ],
)
def test_a_setting_the_policy_does_not_take_or_out_of_range_is_refused_naming_the_field(settings, field):
    with pytest.raises(ValidationError) as err:
        DiskConfig(**settings)
    assert field in str(err.value)


def test_the_flat_transport_carries_the_new_settings():
    req = RolloutRequest.from_flat({"policy": "error_control", "threshold": "0.002", "budget": 12, "reuse": "taylor2"})
    assert (req.disk.threshold, req.disk.budget, req.disk.reuse) == (0.002, 12, "taylor2")


def test_the_record_round_trips_through_the_transport_with_probes_signals_and_tolerance():
    ctrl, _ = _sample_field(DiskConfig(policy="error_control", budget=10, diffusion_steps=30), 0.01)
    rec = ctrl.record()
    back = BranchRecord.unpack(rec.pack())
    assert torch.equal(back.decisions, rec.decisions)
    assert torch.equal(torch.nan_to_num(back.signals, nan=-1.0), torch.nan_to_num(rec.signals, nan=-1.0))
    assert back.tolerance is not None and back.tolerance.tolist() == rec.tolerance.tolist()
    assert back.summaries() == rec.summaries()


def test_the_shipped_calibration_is_the_tiny_models_and_another_models_file_is_refused(tmp_path):
    path = packaged_path("tiny")
    assert path is not None
    cal = load_calibration("tiny")
    assert cal is not None and cal.model == "tiny" and cal.branches["vision"].teacache is not None
    assert cal.meta["scenes"][0] >= 1_900_000  # calibration scenes: far from the evaluation's
    other = tmp_path / "cal.json"
    other.write_text(cal.to_json().replace('"model": "tiny"', '"model": "epona"'))
    with pytest.raises(ValueError, match="made for model 'epona'"):
        load_calibration("tiny", str(other))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="not a calibration file"):
        load_calibration("tiny", str(bad))


def test_disk_calibrate_writes_a_calibration_the_policies_read(tmp_path, capsys):
    from disk.cli import main

    out = tmp_path / "analytic.calibration.json"
    assert main(["calibrate", "--model", "analytic", "--policy", "magcache", "--scenes", "1", "--steps", "1",
                 "--diffusion-steps", "6", "--out", str(out)]) == 0
    cal = load_calibration("analytic", str(out))
    assert cal is not None and len(cal.branches["vision"].times) == 6
    assert cal.branches["vision"].teacache is None  # the analytic model has no probes
    assert cal.meta["scenes"] == [1_900_000]
    # teacache needs probes: refused on the analytic model, naming why
    with pytest.raises(SystemExit):
        main(["calibrate", "--model", "analytic", "--policy", "teacache", "--out", str(tmp_path / "x.json")])
    assert "has no probes" in capsys.readouterr().err
