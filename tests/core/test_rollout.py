"""The rollout engine on the analytic backend: traces replay, seeding, sessions, sub-batches."""

import json
import math

import pytest
import torch

from conftest import synthetic_context
from disk.orchestration import RolloutEngine, build_trace, replay_trace
from disk_client.protocol import DiskConfig


def rollout(model, config, steps=4, batch=3, seeds=None, seed_states=None, ctx_seed=0):
    frames, poses = synthetic_context(model, batch=batch, seed=ctx_seed)
    engine = RolloutEngine(model)
    seeds = list(range(batch)) if seeds is None else seeds
    state = engine.start(frames, poses, seeds, seed_states=seed_states)
    return engine.run(state, config, steps)


def test_trace_schema_and_exact_replay(analytic, tmp_path):
    config = DiskConfig()
    results = rollout(analytic, config, steps=4)
    for sample in range(3):
        trace = json.loads(json.dumps(build_trace(config, results, sample)))
        assert set(trace) == {"config", "steps"}
        assert set(trace["config"]) == {
            "diffusion_steps", "theta", "warmup", "max_skips", "eps", "gamma", "lambda", "gate", "reuse", "policy"
        }
        step = trace["steps"][1]
        assert set(step) == {"step", "warmup", "theta", "beta", "branches"}
        assert set(step["branches"]) == {"trajectory", "vision"}
        br = step["branches"]["vision"]
        assert set(br) == {"decisions", "diffs", "safety", "summary"}
        assert set(br["summary"]) == {"compute", "skip", "compute_ratio", "safety_ratio"}
        assert len(br["decisions"]) == len(br["diffs"]) == len(br["safety"]) == 100
        report = replay_trace(trace)
        assert report.ok, report.mismatches[:5]
        assert report.decisions == 4 * 2 * 100


def test_replay_detects_a_tampered_trace(analytic):
    config = DiskConfig()
    trace = json.loads(json.dumps(build_trace(config, rollout(analytic, config, steps=2), 0)))
    br = trace["steps"][0]["branches"]["trajectory"]
    i = br["decisions"].index("skip")
    br["decisions"][i] = "compute"
    report = replay_trace(trace)
    assert not report.ok and any(f"i={i}" in m for m in report.mismatches)
    trace2 = json.loads(json.dumps(build_trace(config, rollout(analytic, config, steps=2), 0)))
    trace2["steps"][1]["warmup"] += 1
    assert not replay_trace(trace2).ok


@pytest.mark.parametrize("reuse", ["hold", "linear"])
def test_replay_for_each_policy_and_reuse(analytic, reuse):
    for config in (
        DiskConfig(reuse=reuse),
        DiskConfig(reuse=reuse, gate="none"),
        DiskConfig(reuse=reuse, policy="uniform", uniform_steps=20),
        DiskConfig(reuse=reuse, policy="none", diffusion_steps=20),
        DiskConfig(reuse=reuse, theta=0.05, warmup=0, max_skips=8, gamma=1.5, lambda_=2.0),
    ):
        results = rollout(analytic, config, steps=3, batch=2)
        trace = json.loads(json.dumps(build_trace(config, results, 1)))
        assert trace["config"]["reuse"] == reuse
        report = replay_trace(trace)
        assert report.ok, (config, report.mismatches[:3])


def test_seeding_between_rollout_steps(analytic):
    config = DiskConfig(gamma=0.5, lambda_=1.0)
    results = rollout(analytic, config, steps=4)
    assert results[0].warmup.tolist() == [3, 3, 3]
    assert results[0].theta.tolist() == [0.01] * 3
    for prev, cur in zip(results, results[1:]):
        for b in range(3):
            beta = float(prev.beta[b])
            rho_t = prev.records["trajectory"].summaries()[b].safety_ratio
            rho_v = prev.records["vision"].summaries()[b].safety_ratio
            assert beta == max(rho_t, rho_v)
            assert int(cur.warmup[b]) == max(3, math.floor(0.5 * beta * 100))
            assert float(cur.theta[b]) == 0.01 * (1 + 1.0 * beta)


def test_gamma_at_least_one_makes_the_warmup_grow(analytic):
    """With gamma >= 1, rho_s >= W_s / K, so W_{s+1} >= W_s: the warm-up never shrinks."""
    config = DiskConfig(gamma=1.0)
    results = rollout(analytic, config, steps=6, batch=2)
    for b in range(2):
        w = [int(r.warmup[b]) for r in results]
        assert w == sorted(w), w
        assert w[-1] > w[0]


def test_session_continuation_is_seeded_from_the_last_summaries(analytic):
    config = DiskConfig()
    first = rollout(analytic, config, steps=2, batch=2)
    seeds = first[-1].seed_states()
    second = rollout(analytic, config, steps=1, batch=2, seed_states=seeds)
    for b in range(2):
        beta = seeds[b].beta
        assert float(first[-1].beta[b]) == beta
        assert int(second[0].warmup[b]) == max(3, math.floor(0.5 * beta * 100))
        assert float(second[0].theta[b]) == 0.01 * (1 + beta)


def test_batch_equals_per_sample_runs(analytic):
    config = DiskConfig()
    batch = rollout(analytic, config, steps=3, batch=3, seeds=[11, 12, 13])
    frames, poses = synthetic_context(analytic, batch=3)
    for b in range(3):
        engine = RolloutEngine(analytic)
        state = engine.start(frames[b : b + 1], poses[b : b + 1], [11 + b])
        single = engine.run(state, config, 3)
        for rb, rs in zip(batch, single):
            for br in ("trajectory", "vision"):
                assert torch.equal(rb.records[br].decisions[:, b], rs.records[br].decisions[:, 0])
            assert torch.allclose(rb.latents[b], rs.latents[0], atol=1e-6)
            assert torch.allclose(rb.trajectory[b], rs.trajectory[0], atol=1e-5)
            assert torch.equal(rb.frames[b], rs.frames[0])


def test_skipped_steps_issue_no_network_call(analytic):
    results = rollout(analytic, DiskConfig(), steps=2, batch=1)
    for r in results:
        for br in ("trajectory", "vision"):
            assert r.network_calls[br] == int(r.evaluations(br)[0]) < 100
    none = rollout(analytic, DiskConfig(policy="none"), steps=1, batch=2)[0]
    assert none.network_calls == {"trajectory": 100, "vision": 100}


def test_gate_forces_vision_where_the_trajectory_is_unsafe(analytic):
    r = rollout(analytic, DiskConfig(), steps=1, batch=2)[0]
    traj_sigma = r.records["trajectory"].safety
    assert bool(r.records["vision"].decisions[traj_sigma].all())
    assert torch.equal(r.gate_triggers(), traj_sigma.sum(0))
    off = rollout(analytic, DiskConfig(gate="none"), steps=1, batch=2)[0]
    assert int(off.records["vision"].forced.sum()) == 0 and int(off.gate_triggers().sum()) == 0


def test_rollout_outputs_and_window(analytic):
    frames, poses = synthetic_context(analytic, batch=2)
    engine = RolloutEngine(analytic)
    state = engine.start(frames, poses, [0, 1])
    r = engine.step(state, DiskConfig())
    assert r.frames.shape == (2, 64, 128, 3) and r.frames.dtype == torch.uint8
    assert r.trajectory.shape == (2, 15, 3)
    assert torch.equal(state.poses[:, -1], r.trajectory[:, 0])
    assert torch.equal(state.latents[:, -1], r.latents)
    assert state.step == 1
    # the analytic trajectory extrapolates the last motion: about k times the last delta forward
    assert torch.allclose(r.trajectory[:, :, 0], poses[:, -1:, 0] * torch.arange(1, 16), atol=2.5)
    assert set(r.timings) >= {"mst_s", "trajectory_s", "vision_s", "decode_s", "controller_s", "total_s"}


def test_bad_context_is_rejected_with_the_field_name(analytic):
    frames, poses = synthetic_context(analytic, batch=1)
    engine = RolloutEngine(analytic)
    with pytest.raises(ValueError, match=r"frames: expected shape \[B, 10, 64, 128, 3\]"):
        engine.start(frames[:, :5], poses, [0])
    with pytest.raises(ValueError, match="frames: expected dtype uint8"):
        engine.start(frames.float(), poses, [0])
    bad = poses.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="poses: must be finite"):
        engine.start(frames, bad, [0])
    with pytest.raises(ValueError, match="seeds: expected 1"):
        engine.start(frames, poses, [0, 1])


@pytest.mark.parametrize("gate", ["trajectory_to_vision_warmup_stall", "trajectory_to_vision_cap"])
def test_gate_variants_force_their_flags_and_replay(analytic, gate):
    from disk.orchestration.controller import gate_force

    results = rollout(analytic, DiskConfig(gate=gate), steps=2, batch=2)
    for r in results:
        force = gate_force(gate, r.records["trajectory"])
        assert bool(r.records["vision"].decisions[force].all())
        assert torch.equal(r.gate_triggers(), force.sum(0))
    trace = json.loads(json.dumps(build_trace(DiskConfig(gate=gate), results, 1)))
    assert trace["config"]["gate"] == gate
    report = replay_trace(trace)
    assert report.ok, report.mismatches[:3]
    # a trace replayed under another gate disagrees where the forwarded flags differ
    if gate == "trajectory_to_vision_cap":
        trace["config"]["gate"] = "none"
        assert not replay_trace(trace).ok
