"""Against a real Triton Inference Server (started and stopped here, on free loopback ports): the
deployments besides the analytic ones of test_triton.py: the tiny model (its rollouts against the
embedded engine, the probing policies, cancelling a stream) and branch models whose COND cache is
too small for a batch."""

import time

import numpy as np
import pytest

pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
pytest.importorskip("tritonclient.grpc")

from disk.models import load_world_model  # noqa: E402
from disk.orchestration import replay_trace  # noqa: E402
from disk.triton.launcher import TritonServer  # noqa: E402
from disk_client.protocol import DiskConfig  # noqa: E402
from disk_client.triton import assemble_trace, stream_rollout  # noqa: E402
from prom import metric, metrics  # noqa: E402
from triton_rollouts import assert_same, cond_cache, embedded, start  # noqa: E402

pytestmark = [pytest.mark.triton, pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory):
    server = start("tiny", tmp_path_factory)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def small_cache_server(tmp_path_factory):
    """The analytic model behind branch models whose COND cache holds one sample's row."""
    import shutil

    from disk.models.base import cond_spec
    from disk.triton.launcher import DEFAULT_MODEL_REPOSITORY

    model = load_world_model("analytic").model
    row = 4 * sum(int(np.prod(s)) for s in cond_spec(model).values())
    repo = tmp_path_factory.mktemp("repo") / "model_repository"
    shutil.copytree(DEFAULT_MODEL_REPOSITORY, repo)
    for name in ("trajdit", "visdit"):
        cfg = repo / name / "config.pbtxt"
        text = cfg.read_text()
        assert 'key: "cond_cache_mb" value: { string_value: "256" }' in text
        cfg.write_text(text.replace('string_value: "256"', f'string_value: "{1.5 * row / 2**20:.6f}"'))
    log = tmp_path_factory.mktemp("triton") / "small-cache.log"
    env = {"DISK_MODEL": "analytic", "DISK_TRITON_SAMPLING": "per_evaluation"}
    server = TritonServer.on_free_ports(model_repository=repo, log_file=log, env=env).start(timeout=180)
    yield server
    server.stop()


def test_tiny_model_through_triton_equals_embedded(tiny_server):
    cfg = {"diffusion_steps": 30}
    steps = list(stream_rollout(tiny_server.grpc_url, {"steps": 2, "seed": 2, **cfg}))
    local = embedded("tiny", 2, 1, 2, DiskConfig(**cfg))
    assert_same(steps, local, atol=1e-5)


@pytest.mark.parametrize("settings", [{"policy": "teacache", "threshold": 0.1}, {"policy": "first_block"}])
def test_the_probing_policies_through_triton_equal_embedded_and_count_their_probes(tiny_server, settings):
    from disk.orchestration.calibration import load_calibration

    # the branch models sample in process (per_branch), where the partial network calls are
    cfg = {"diffusion_steps": 20, **settings}
    steps = list(stream_rollout(tiny_server.grpc_url, {"steps": 2, "seed": 3, "trace": True, **cfg}))
    local = embedded("tiny", 3, 1, 2, DiskConfig(**cfg))
    assert_same(steps, local, atol=1e-5)
    for r in steps:
        assert r.event.probes is not None and r.event.probes["vision"] == [20]
    calibration = load_calibration("tiny") if cfg["policy"] == "teacache" else None
    report = replay_trace(assemble_trace(steps), calibration)
    assert report.ok, report.mismatches[:3]


def test_an_evicted_cond_is_resent_and_the_stream_is_unchanged(small_cache_server):
    server = small_cache_server
    cfg = {"steps": 2, "seed": 6, "batch": 2, "theta": 0.05}
    before = metrics(server)
    steps = list(stream_rollout(server.grpc_url, cfg))
    after = metrics(server)
    assert_same(steps, embedded("analytic", 6, 2, 2, DiskConfig(theta=0.05)), atol=1e-5)
    for model, b in (("trajdit", "trajectory"), ("visdit", "vision")):
        calls = sum(s.event.network_calls[b] for s in steps)
        got = {k: v - cond_cache(before, model)[k] for k, v in cond_cache(after, model).items()}
        # two rows never fit: a two-sample request after the first misses, and is resent with COND
        assert got["miss"] > 0 and got["hit"] + got["miss"] == calls - 2, (model, got)
        assert got["store"] >= 2 * 2 + got["miss"]  # each resend stores the rows it carries again
        # Triton's own count: one request per call, and one more per miss (the resend)
        n = sum(
            metric(after, f"nv_inference_request_{o}", model=model)
            - metric(before, f"nv_inference_request_{o}", model=model)
            for o in ("success", "failure")
        )
        assert n == calls + got["miss"]


def test_cancelling_a_stream_stops_the_orchestrator(tiny_server):
    before = metrics(tiny_server)
    got = list(stream_rollout(tiny_server.grpc_url, {"steps": 40, "seed": 0}, cancel_after=1))
    assert len(got) == 1
    deadline = time.time() + 30
    while time.time() < deadline:
        now = metrics(tiny_server)
        if metric(now, "disk_rollout_requests_total", outcome="cancelled") > metric(
            before, "disk_rollout_requests_total", outcome="cancelled"
        ):
            break
        time.sleep(0.2)
    done = metric(now, "disk_rollout_steps_total") - metric(before, "disk_rollout_steps_total")
    assert (
        metric(now, "disk_rollout_requests_total", outcome="cancelled")
        == metric(before, "disk_rollout_requests_total", outcome="cancelled") + 1
    )
    assert done <= 2, done  # stopped within a step of the cancellation, not after 40
    assert metric(now, "disk_active_rollouts") == 0
    # and the server keeps serving
    assert len(list(stream_rollout(tiny_server.grpc_url, {"steps": 1, "seed": 0, "diffusion_steps": 5}))) == 1
