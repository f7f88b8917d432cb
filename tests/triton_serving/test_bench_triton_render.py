"""The Triton section of ``make bench`` renders from a measurement (its render once crashed after a
wire change and nothing caught it). The measurement here is small and real but taken without a
Triton server: the analytic model's embedded rollouts, and the Triton path's rows built from the
same results through the wire's own STEP document (what ``disk_rollout`` sends and the client
parses); no timing is asserted."""

from __future__ import annotations

import json
import statistics
import time

import pytest
import torch

from disk.bench import triton as bench
from disk.bench import triton_render
from disk.bench.triton_sizing import (
    NETWORK_MODELS,
    SHIPPED_VARIANT,
    SIZING_VARIANTS,
    choose,
    floor_cases,
    read_settings,
    rollout_repository,
    threads_alone,
)
from disk.models import load_world_model
from disk.orchestration import RolloutEngine
from disk.orchestration.trace import step_info
from disk.triton.launcher import DEFAULT_MODEL_REPOSITORY
from disk_client import protocol as P
from disk_client.protocol import DiskConfig
from disk_client.step import Step

K = 8


def _wire(result) -> Step:
    """A StepResult as the Triton client sees it: the STEP JSON parsed into the client's event."""
    event = P.StepEvent.model_validate_json(json.dumps(step_info(result)))
    return Step(result.frames.numpy(), result.trajectory.numpy(), event)


def _at_threads(n: int, fn, *args):
    own = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(own)


def _measurement(threads: int | None = None) -> dict:
    """``threads``: the count of the embedded row at default settings (torch's own here by default)."""
    model = load_world_model("analytic").model
    engine = RolloutEngine(model)
    threads = threads or torch.get_num_threads()
    res: dict = {"latency": {}, "throughput": {}, "threads": threads, "weights": "analytic", "load": {}}
    res["load"]["start"] = bench._load()
    for name, settings in bench.POLICIES.items():
        cfg = DiskConfig(**{**settings, "diffusion_steps": K})
        emb = bench._embedded_steps(engine, model, cfg, [0], 2)
        res["latency"][name] = {
            "embedded (1 thread)": emb,
            f"embedded ({threads} threads)": _at_threads(threads, bench._embedded_steps, engine, model, cfg, [1], 2),
            "triton": [(t, _wire(r)) for t, r in emb],
            bench.PER_EVALUATION: [(t, _wire(r)) for t, r in emb],
        }
        for path, n in (("triton", 1), ("triton", 4), (bench.PER_EVALUATION, 4), ("embedded (1 thread)", 1)):
            t0 = time.perf_counter()
            bench._embedded_steps(engine, model, cfg, list(range(n)), 1)
            res["throughput"][(path, name, n)] = n / (time.perf_counter() - t0)
    cases, cond_bytes = floor_cases(model)
    t0 = time.perf_counter()
    model.condition(torch.zeros(1, model.context_frames, *model.vision_shape), torch.zeros(1, model.context_frames, 3))
    ms = 1000 * (time.perf_counter() - t0)
    res["floor"] = {
        "cond_bytes": cond_bytes,
        "calls": {name: ms * (2 + i) for i, name in enumerate(cases)},
        "eval_ms": {"trajectory": ms, "vision": ms},
    }
    res["sizing"] = {
        (v, m, c): {"throughput": 100.0 / c, "p50_ms": ms * c, "p95_ms": 2 * ms * c, "n": 10}
        for v in SIZING_VARIANTS
        for m in NETWORK_MODELS
        for c in (1, 2, 4)
    }
    # whole rollouts under the shipped configuration and the choice: the embedded engine's rollouts
    # at 1 and 4 samples stand in for the servers' cells
    picks = choose(res["sizing"])
    res["sizing_rollouts"] = {}
    for name in ("shipped", "chosen"):
        for policy, settings in bench.POLICIES.items():
            cfg = DiskConfig(**{**settings, "diffusion_steps": K})
            for n in (1, 4):
                cells = []
                for _ in range(2):
                    t0 = time.perf_counter()
                    bench._embedded_steps(engine, model, cfg, list(range(n)), 1)
                    cells.append(n / (time.perf_counter() - t0))
                res["sizing_rollouts"][(name, policy, n)] = cells
    res["picks"] = picks
    res["load"]["rollouts"] = res["load"]["sizing"] = bench._load()
    return res


@pytest.mark.slow
def test_overheads_are_taken_against_the_embedded_row_of_the_threads_triton_computed_with():
    """A rollout alone on the orchestrator computes with its ``threads_alone`` (2 as shipped), as every
    rollout of the latency rows is: the overheads subtract the embedded row of that thread count, and
    the 1-thread target row no longer calls itself the stricter comparison."""
    assert threads_alone(DEFAULT_MODEL_REPOSITORY) == 2
    res = _measurement(threads=2)  # the CPU configuration's threads_alone, whatever the suite's own count
    n = res["threads_alone"] = 2
    text = triton_render.render(res, k=K)
    lat = res["latency"]["none"]
    per_eval = (
        statistics.median(t for t, _ in lat[bench.PER_EVALUATION])
        - statistics.median(t for t, _ in lat[f"embedded ({n} threads)"])
    ) / (2 * K)
    assert f"Triton minus embedded at {n} threads (as Triton's networks computed: `threads_alone`), over {2 * K} evaluations): **{1000 * per_eval:.2f} ms**" in text
    assert "the stricter comparison" not in text and f"computed these lone rollouts at {n} (`threads_alone`)" in text
    assert "networks and the decoder of a rollout that is the orchestrator's only one" in text


@pytest.mark.slow
def test_the_triton_section_renders_from_a_measurement():
    res = _measurement()
    text = triton_render.render(res, k=K)
    lines = text.splitlines()
    assert lines[0] == f"<!-- bench:{bench.SECTION}:start -->"
    assert lines[-1] == f"<!-- bench:{bench.SECTION}:end -->"
    for policy, rows in res["latency"].items():
        for path in rows:
            assert any(line.startswith(f"| {policy} | {path} | 2 |") for line in lines), (policy, path)
    assert "serving overhead per network evaluation" in text
    assert "### Triton's floor beside our models" in text
    for branch, what in res["floor"]["calls"]:
        assert any(line.startswith(f"| {branch} | {what} |") for line in lines), what
    assert "### Sizing" in text and "### Targets (issue 12) against their goals" in text
    for m, pick in res["picks"].items():
        assert any(line.startswith(f"- `{m}`: {pick} (") for line in lines), m
    for name, policy, n in res["sizing_rollouts"]:
        assert any(line.startswith(f"| {name} | {policy} | {n} |") for line in lines), (name, policy, n)
    assert sum("the choice over the shipped configuration" in line for line in lines) == 2 * len(bench.POLICIES)
    verdicts = ("The choice holds in whole rollouts", "A trade, not a choice", "The choice does not hold")
    assert sum(v in text for v in verdicts) == 1
    targets = [line for line in lines if line.startswith("| Triton / embedded per rollout step")]
    assert len(targets) == 2 * len(bench.POLICIES)
    assert sum("`triton_sampling` `per_evaluation` (not the default)" in line for line in lines) == len(bench.POLICIES)
    assert "a branch per request): Triton minus embedded at 1 thread, per rollout step" in text
    assert sum(line.startswith("| our cost per ") for line in lines) == 2
    # every table row has as many cells as its header
    header = None
    for line in lines:
        if not line.startswith("|"):
            header = None
            continue
        cells = line.count("|")
        if header is None:
            header = cells
        assert cells == header, line


def test_the_sizing_compares_against_what_the_repository_ships():
    """SHIPPED_VARIANT is what every network model's configurations hold (the default one and the
    CPU one), so the whole-rollout comparison measures the shipped configuration."""
    shipped = {name: [value] for name, value in SIZING_VARIANTS[SHIPPED_VARIANT].items()}
    for m in NETWORK_MODELS:
        for cfg in (DEFAULT_MODEL_REPOSITORY / m / "config.pbtxt", DEFAULT_MODEL_REPOSITORY / m / "configs" / "cpu.pbtxt"):
            assert read_settings(cfg) == shipped, cfg


def test_a_variant_rewrites_each_setting_once(tmp_path):
    """What the sweep and the whole-rollout check start: each network model's configuration with
    the variant's values, read back through the same patterns."""
    variants = dict.fromkeys(NETWORK_MODELS, "2 instances, no delay")
    repo = rollout_repository(tmp_path / "repo", variants)
    want = {name: [value] for name, value in SIZING_VARIANTS["2 instances, no delay"].items()}
    for m in NETWORK_MODELS:
        assert read_settings(repo / m / "config.pbtxt") == want, m
