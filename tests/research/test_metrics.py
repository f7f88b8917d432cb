"""Metrics on cases with known answers."""

import numpy as np
import pytest

from disk.evaluation.metrics import RandomConvFeatures, frechet_distance, l2_at_horizons, psnr, ssim


def test_l2_at_horizons():
    truth = np.zeros((2, 15, 3))
    pred = np.zeros((2, 15, 3))
    pred[0, 4, :2] = (3.0, 4.0)  # 1 s: 5 m
    pred[1, 14, 1] = -2.0  # 3 s: 2 m
    pred[:, :, 2] = 30.0  # yaw does not count
    out = l2_at_horizons(pred, truth)
    assert out["1s"].tolist() == [5.0, 0.0] and out["3s"].tolist() == [0.0, 2.0] and out["2s"].tolist() == [0.0, 0.0]


def test_psnr_known_values():
    a = np.zeros((4, 8, 8, 3), np.uint8)
    assert psnr(a, a) == float("inf")
    b = a + 10
    assert psnr(a, b) == pytest.approx(10 * np.log10(255**2 / 100))


def test_ssim_identical_and_degraded():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (2, 32, 32, 3)).astype(np.uint8)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-9)
    noisy = np.clip(a + rng.normal(0, 40, a.shape), 0, 255)
    assert 0 < ssim(a, noisy) < 0.9
    assert ssim(a, 255 - a) < 0  # anti-correlated


def test_frechet_distance_known_answers():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, 3))
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-8)
    # same covariance, mean shifted by (1, 2, 0): FD = |dmu|^2 = 5 (up to sampling noise)
    y = rng.normal(size=(4000, 3)) + np.array([1.0, 2.0, 0.0])
    assert frechet_distance(x, y) == pytest.approx(5.0, abs=0.25)
    # N(0, I) vs N(0, 4I) in d dims: tr(I + 4I - 2*2I) = d
    z = rng.normal(size=(4000, 3)) * 2
    assert frechet_distance(x, z) == pytest.approx(3.0, abs=0.4)


def test_random_features_are_fixed_and_discriminative():
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (3, 64, 128, 3)).astype(np.uint8)
    f1, f2 = RandomConvFeatures(0)(frames), RandomConvFeatures(0)(frames)
    assert f1.shape == (3, 256) and np.array_equal(f1, f2)
    assert not np.array_equal(f1, RandomConvFeatures(1)(frames))


# -- the serving metrics of diffusion steps (issue 29): disk_gateway_diffusion_steps_total and Triton's
# disk_diffusion_steps_total, and their deprecated old names, still exported for one release


def exposition(text: str) -> tuple[dict, dict]:
    """A Prometheus text exposition's HELP texts by family (as exposed: counters with ``_total``) and
    its sample values by (name, sorted labels)."""
    from prometheus_client.parser import text_string_to_metric_families

    helps, values = {}, {}
    for family in text_string_to_metric_families(text):
        helps[family.name + ("_total" if family.type == "counter" else "")] = family.documentation
        for s in family.samples:
            values[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return helps, values


def series(values: dict, name: str) -> dict:
    return {labels: v for (n, labels), v in values.items() if n == name}


def test_gateway_diffusion_steps_by_decision_and_the_deprecated_evaluations():
    """A rollout's computed + skipped steps are K x branches x steps x batch, the computed ones are the
    network evaluations the rollout reports, under its policy only; the deprecated
    disk_gateway_network_evaluations_total still exports the same series and values, its HELP saying so."""
    import httpx

    from disk.gateway.app import create_app
    from disk.gateway.metrics import DECISIONS, POLICIES
    from disk_client.protocol import BRANCHES
    from gateway_server import Gateway, embedded_backend, settings

    new, old = "disk_gateway_diffusion_steps_total", "disk_gateway_network_evaluations_total"
    s = settings()
    with Gateway(create_app(embedded_backend(s), s)) as g:
        helps, before = exposition(httpx.get(g.url + "/metrics", timeout=10).text)
        # every branch, decision and policy exported at 0 from the start
        labels = {tuple(sorted({"branch": b, "decision": d, "policy": p}.items()))
                  for b in BRANCHES for d in DECISIONS for p in POLICIES}
        assert set(series(before, new)) == labels and set(series(before, old)) == labels
        assert set(series(before, new).values()) == {0.0}
        assert helps[old] == f"DEPRECATED: use {new}; removed in the next release"
        assert not helps[new].startswith("DEPRECATED") and "network evaluation" in helps[new]

        k, steps, batch = 8, 2, 2
        body = {"steps": steps, "batch": batch, "seed": 3, "stream": False, "disk": {"diffusion_steps": k}}
        r = httpx.post(g.url + "/v1/rollouts", json=body, timeout=60)
        assert r.status_code == 200, r.text
        events = r.json()["steps"]
        _, after = exposition(httpx.get(g.url + "/metrics", timeout=10).text)

    def moved(name, **want):
        return sum(v - before[(name, lab)] for lab, v in series(after, name).items()
                   if want.items() <= dict(lab).items())

    total = 0.0
    for b in BRANCHES:
        computed = sum(sum(e["evaluations"][b]) for e in events)
        assert 0 < computed < k * batch * steps  # DISK skipped some and computed some
        assert moved(new, branch=b, decision="computed", policy="disk") == computed
        assert moved(new, branch=b, decision="skipped", policy="disk") == k * batch * steps - computed
        total += moved(new, branch=b)
    assert total == k * len(BRANCHES) * steps * batch
    assert moved(new, policy="disk") == moved(new)  # nothing under the other policies
    # the deprecated series: the same values, label for label
    assert {dict(lab)["decision"] for lab in series(after, old)} == set(DECISIONS)
    assert series(after, old) == series(after, new)


def test_triton_diffusion_steps_by_decision_and_the_deprecated_evaluations():
    """Triton's orchestrator metrics (disk.triton.metrics over a stub of the Triton python backend's
    module that keeps each counter's value) after a real rollout of the analytic model:
    disk_diffusion_steps_total's computed + skipped are K x branches x steps x batch, computed the
    evaluations of the step results; the deprecated disk_network_evaluations_total counts the same."""
    import types
    from typing import get_args

    import torch

    from backend_stub import over_stub
    from disk.models import load_world_model
    from disk.orchestration import RolloutEngine
    from disk.world import scene_contexts
    from disk_client.protocol import BRANCHES, DiskConfig, Policy

    helps: dict = {}
    counters: dict = {}

    class MetricFamily:
        COUNTER, GAUGE, HISTOGRAM = "counter", "gauge", "histogram"

        def __init__(self, name, description, kind):
            self.name, self.kind = name, kind
            helps[name] = description

        def Metric(self, labels, buckets=None):  # noqa: N802 - the Triton API's name
            key = (self.name, tuple(sorted(labels.items())))
            counters.setdefault(key, 0)

            def increment(v):
                assert v >= 0 or self.kind == self.GAUGE, (key, v)
                counters[key] += v

            return types.SimpleNamespace(increment=increment, observe=lambda v: None)

    with over_stub("disk.triton.metrics", MetricFamily=MetricFamily) as metrics:
        rm = metrics.RolloutMetrics()

    new, old = "disk_diffusion_steps_total", "disk_network_evaluations_total"
    assert helps[old] == f"DEPRECATED: use {new}; removed in the next release"
    assert not helps[new].startswith("DEPRECATED") and "network evaluation" in helps[new]
    policies = get_args(Policy)
    labels = {tuple(sorted({"branch": b, "decision": d, "policy": p}.items()))
              for b in BRANCHES for d in ("computed", "skipped") for p in policies}
    assert {lab for n, lab in counters if n == new} == labels == {lab for n, lab in counters if n == old}

    model = load_world_model("analytic").model
    k, steps, batch, seeds = 12, 2, 2, [7, 8]
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    engine = RolloutEngine(model)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    results = engine.run(state, DiskConfig(diffusion_steps=k), steps)
    for r in results:
        rm.step(r, 0.01, "disk")

    def count(name, **want):
        return sum(v for (n, lab), v in counters.items() if n == name and want.items() <= dict(lab).items())

    for b in BRANCHES:
        computed = sum(int(r.evaluations(b).sum()) for r in results)
        assert 0 < computed < k * batch * steps
        assert count(new, branch=b, decision="computed", policy="disk") == computed
        assert count(new, branch=b, decision="skipped", policy="disk") == k * batch * steps - computed
    assert count(new) == count(new, policy="disk") == k * len(BRANCHES) * steps * batch
    for (n, lab), v in counters.items():  # the deprecated series: the same values, label for label
        if n == new:
            assert counters[(old, lab)] == v, lab
