"""The HTTP gateway over real HTTP (uvicorn on a free loopback port), with each backend."""

import base64
import io
import json
import threading
import time
from typing import get_args

import httpx
import numpy as np
import pytest
from PIL import Image

from disk.gateway.app import create_app
from disk.gateway.backends import EmbeddedBackend
from disk.models import load_world_model
from disk.service import RolloutService
from disk.world import Scene
from disk_client.protocol import Policy
from gateway_server import Gateway, decisions_of, embedded_backend, embedded_run, settings
from prom import metric
from sse import sse_blocks, sse_events


@pytest.fixture(scope="module")
def gw():
    s = settings(max_concurrency=8, max_body_bytes=2_000_000)
    with Gateway(create_app(embedded_backend(s), s)) as g:
        yield g


@pytest.mark.slow
def test_sse_stream_frames_poses_summaries(gw):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 3, "seed": 4, "batch": 2, "trace": True}, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    events = sse_events(r.text)
    assert [e for e, _ in events] == ["frame"] * 3 + ["summary"]
    first = events[0][1]
    img = Image.open(io.BytesIO(base64.b64decode(first["frames"][1])))
    assert img.size == (128, 64)
    assert np.asarray(first["trajectory"]).shape == (2, 15, 3)
    assert set(first["seed_states"][0]) == {"trajectory", "vision"}
    assert [b["id"] for b in sse_blocks(r.text)[:3]] == ["0", "1", "2"]
    assert r.headers["cache-control"] == "no-cache" and r.headers["x-accel-buffering"] == "no"
    want = decisions_of(embedded_run(4, 2, 3))
    assert [d["decisions"] for _, d in events[:3]] == want
    assert events[-1][1]["steps"] == 3 and len(events[-1][1]["seed_states"]) == 2


def test_ndjson_and_single_json(gw):
    with httpx.stream("POST", gw.url + "/v1/rollouts", json={"steps": 2}, headers={"Accept": "application/x-ndjson"}, timeout=60) as r:
        lines = [json.loads(x) for x in r.iter_lines() if x]
    assert [x["event"] for x in lines] == ["frame", "frame", "summary"]
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 2, "stream": False}, timeout=60)
    doc = r.json()
    assert r.status_code == 200 and len(doc["steps"]) == 2 and doc["summary"]["steps"] == 2


def test_client_context(gw):
    frames, poses = Scene(7).context(index=9, frames=10)

    def b64(f):
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        return base64.b64encode(buf.getvalue()).decode()

    body = {"steps": 1, "seed": 7, "context": {"frames": [[b64(f) for f in frames]], "poses": [poses.tolist()]}, "stream": False}
    r = httpx.post(gw.url + "/v1/rollouts", json=body, timeout=60)
    assert r.status_code == 200
    assert r.json()["steps"][0]["decisions"] == decisions_of(embedded_run(7, 1, 1))[0]


@pytest.mark.parametrize(
    "body, status, needle",
    [
        ({"disk": {"theta": -1}}, 422, "theta"),
        ({"disk": {"policy": "fast"}}, 422, "policy"),
        ({"disk": {"diffusion_steps": 0}}, 422, "diffusion_steps"),
        ({"disk": {"max_skips": 1e9}}, 422, "max_skips"),
        ({"disk": {"eps": 2}}, 422, "eps"),
        ({"disk": {"gamma": -1}}, 422, "gamma"),
        ({"disk": {"lambda": -1}}, 422, "lambda"),
        ({"disk": {"gate": "x"}}, 422, "gate"),
        ({"disk": {"warp": 1}}, 422, "warp"),
        ({"steps": 0}, 422, "steps"),
        ({"steps": 10_000}, 422, "steps: must be <= 200"),
        ({"steps": "many"}, 422, "steps"),
        ({"batch": 100}, 422, "batch: must be <= 16"),
        ({"seed": -3}, 422, "seed"),
        ({"scenario": "moon"}, 422, "scenario"),
        ({"session_id": ""}, 422, "session_id"),
        ({"seed_states": [1]}, 422, "seed_states"),
        ({"context": {"frames": [["!!notbase64"] * 10], "poses": [[[1, 0, 0]] * 10]}}, 422, "context.frames[0][0]: not a base64 PNG"),
        ({"context": {"frames": [["aGVsbG8="] * 10], "poses": [[[1, 0, 0]] * 10]}}, 422, "not a base64 PNG"),
        ({"context": {"frames": [["x"] * 3], "poses": [[[1, 0, 0]] * 3]}}, 422, "expected 10 frames"),
        ({"extra": 1}, 422, "extra"),
        ({"disk": {"warmup": -1}}, 422, "warmup"),
        ({"disk": {"reuse": "cubic"}}, 422, "reuse"),
        ({"disk": {"uniform_steps": 101}}, 422, "disk.uniform_steps: must be <= diffusion_steps (100)"),
        ({"disk": {"theta": "small"}}, 422, "theta"),
        ({"start_step": -1}, 422, "start_step"),
        ({"scenario_seed": -1}, 422, "scenario_seed"),
        ({"trace_sample": 2, "batch": 2}, 422, "trace_sample: must be in [0, 1]"),
        ({"seed_states": [], "batch": 2}, 422, "seed_states: expected 2 entries"),
        ({"stream": "sometimes"}, 422, "stream"),
        ({"context": {"frames": [["x"] * 10], "poses": [[[1, 0, 0]] * 10] * 2}}, 422, "context.poses: expected 1 samples"),
        ({"context": {"frames": [["x"] * 10], "poses": [[[1, 0]] * 10]}}, 422, "context.poses"),
        ({"context": {"frames": [], "poses": []}}, 422, "context.frames"),
        ({"disk": {"budget": 10}}, 422, "disk.budget: policy disk does not take it"),
        ({"disk": {"policy": "fixed", "budget": 101}}, 422, "disk.budget"),
        ({"disk": {"policy": "teacache"}}, 422, "disk.policy: teacache needs probes"),
        ({"disk": {"policy": "first_block"}}, 422, "disk.policy: first_block needs probes"),
        ({"disk": {"policy": "error_control", "threshold": -1}}, 422, "disk.threshold"),
        ({"disk": {"reuse": "taylor3"}}, 422, "disk.reuse"),
        ({"disk": {"policy": "first_block", "corrector": True}}, 422, "disk.corrector: policy first_block does not"),
        ({"disk": {"policy": "fixed", "corrector": "yes"}}, 422, "disk.corrector"),
    ],
)
def test_bad_input_is_answered_4xx_naming_the_field(gw, body, status, needle):
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, **body} if "steps" not in body else body, timeout=30)
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]["message"], r.text


def test_the_step_policies_beside_disk_serve_through_the_gateway(gw):
    # the analytic backend: no probes (teacache, first_block refused above), a shipped calibration
    for disk, want in (({"policy": "fixed", "budget": 7, "diffusion_steps": 20}, 7), ({"policy": "error_control", "budget": 6, "diffusion_steps": 20}, None)):
        r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 2, "batch": 2, "stream": False, "disk": disk}, timeout=60)
        assert r.status_code == 200, r.text
        steps = r.json()["steps"]
        for st in steps:
            for b in ("trajectory", "vision"):
                ev = st["evaluations"][b]
                assert all(e == want for e in ev) if want else all(1 <= e <= 6 for e in ev), (disk, ev)
        if disk["policy"] == "error_control":  # its seeded tolerance travels in the summaries
            assert all(s["vision"]["tolerance"] > 0 for s in steps[-1]["seed_states"])


def test_wrong_frame_size_broken_json_and_oversized_body(gw):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(buf, format="PNG")
    small = base64.b64encode(buf.getvalue()).decode()
    r = httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "context": {"frames": [[small] * 10], "poses": [[[1, 0, 0]] * 10]}})
    assert r.status_code == 422 and "expected 128x64 pixels, got 32x32" in r.text
    r = httpx.post(gw.url + "/v1/rollouts", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = httpx.post(gw.url + "/v1/rollouts", content=b"x" * 2_100_000, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "body: must be <= 2000000 bytes" in r.text

    def chunked():  # no Content-Length: the gateway stops reading at the limit
        for _ in range(100):
            yield b"x" * 100_000

    r = httpx.post(gw.url + "/v1/rollouts", content=chunked(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "body: must be <= 2000000 bytes" in r.text
    assert httpx.get(gw.url + "/healthz").json() == {"status": "ok"}
    assert httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60).status_code == 200


def test_health_ready_metrics_docs(gw):
    assert httpx.get(gw.url + "/readyz").json()["ready"] is True
    httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
    text = httpx.get(gw.url + "/metrics").text
    for name in ("disk_gateway_request_duration_seconds_count", "disk_gateway_time_to_first_frame_seconds_count",
                 "disk_gateway_frames_streamed_total", "disk_gateway_active_rollouts",
                 'disk_gateway_skip_ratio_count{branch="vision",policy="disk"}',
                 'disk_gateway_network_evaluations_total{branch="trajectory",decision="computed",policy="disk"}',
                 'disk_gateway_network_probes_total{branch="vision",policy="disk"}',
                 'disk_gateway_errors_total{kind="invalid"}'):
        assert name in text, name
    api = httpx.get(gw.url + "/openapi.json").json()
    from openapi_spec_validator import validate

    validate(api)  # a valid OpenAPI document, the hand-added rollout body and answers included
    body = api["paths"]["/v1/rollouts"]["post"]["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    schemas = api["components"]["schemas"]
    assert body == "#/components/schemas/RolloutBody" and {"steps", "disk", "context", "stream"} <= set(schemas["RolloutBody"]["properties"])
    assert schemas["DiskConfig"]["properties"]["theta"]["default"] == 0.01
    assert {"401", "413", "422", "429", "503"} <= set(api["paths"]["/v1/rollouts"]["post"]["responses"])
    assert httpx.get(gw.url + "/docs").status_code == 200
    listed = httpx.get(gw.url + "/v1/scenarios").json()
    assert "left_curve" in listed["scenarios"] and listed["splits"]["val"] == [1_000_000, 2_000_000]
    for name in listed["scenarios"]:  # every listed preset is accepted
        assert httpx.post(gw.url + "/v1/rollouts", json={"steps": 1, "scenario": name, "stream": False,
                                                         "disk": {"diffusion_steps": 4}}, timeout=60).status_code == 200


def test_metrics_by_step_policy(gw):
    """Each rollout's steps land under its own step policy (``policy``: the request's disk.policy, the
    Literal's values exactly), non-streamed and streamed; the probes counter is exported at 0 for every
    policy and branch from the start, and neither policy here probes."""
    from disk.gateway.metrics import POLICIES

    assert POLICIES == get_args(Policy)
    before = httpx.get(gw.url + "/metrics").text
    for policy in POLICIES:
        for b in ("trajectory", "vision"):
            assert f'disk_gateway_network_probes_total{{branch="{b}",policy="{policy}"}} 0.0' in before, (b, policy)
            assert f'disk_gateway_skip_ratio_count{{branch="{b}",policy="{policy}"}}' in before, (b, policy)
            for d in ("computed", "skipped"):
                assert f'disk_gateway_network_evaluations_total{{branch="{b}",decision="{d}",policy="{policy}"}}' in before
    k, steps, batch = 8, 2, 2
    for policy, extra, stream in (("uniform", {"uniform_steps": 3}, False), ("disk", {}, True)):
        body = {"steps": steps, "batch": batch, "seed": 5, "stream": stream,
                "disk": {"policy": policy, "diffusion_steps": k, **extra}}
        r = httpx.post(gw.url + "/v1/rollouts", json=body, timeout=60)
        assert r.status_code == 200, r.text
        events = [e for kind, e in sse_events(r.text) if kind == "frame"] if stream else r.json()["steps"]
        assert len(events) == steps and all("probes" not in e for e in events)
        after = httpx.get(gw.url + "/metrics").text

        def delta(name, **labels):
            return metric(after, name, **labels) - metric(before, name, **labels)

        for b in ("trajectory", "vision"):
            computed = sum(sum(e["evaluations"][b]) for e in events)
            if policy == "uniform" and b == "trajectory":
                assert computed == 3 * batch * steps  # N evenly spaced steps per sample and rollout step
            evaluations = "disk_gateway_network_evaluations_total"
            assert delta(evaluations, branch=b, decision="computed", policy=policy) == computed
            assert delta(evaluations, branch=b, decision="skipped", policy=policy) == k * batch * steps - computed
            assert delta("disk_gateway_skip_ratio_count", branch=b, policy=policy) == batch * steps
            for other in set(POLICIES) - {policy}:  # nothing under the other policies
                assert delta(evaluations, branch=b, policy=other) == 0, (policy, other)
                assert delta("disk_gateway_skip_ratio_count", branch=b, policy=other) == 0, (policy, other)
            for any_policy in POLICIES:
                assert metric(after, "disk_gateway_network_probes_total", branch=b, policy=any_policy) == 0
        before = after


def test_api_keys():
    from disk.settings import key_digest

    s = settings(api_keys=f"k1,sha256:{key_digest('k2')}")  # a key may be configured by its digest only
    with pytest.raises(ValueError, match="64 hex digits"):
        settings(api_keys="sha256:abc")
    with Gateway(create_app(embedded_backend(s), s)) as g:
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}).status_code == 401
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1}, headers={"Authorization": "Bearer nope"}).status_code == 401
        ok = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, headers={"Authorization": "Bearer k2"}, timeout=60)
        assert ok.status_code == 200
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, headers={"X-API-Key": "k1"}, timeout=60).status_code == 200


@pytest.mark.slow
def test_concurrency_limit_answers_429_and_disconnect_cancels():
    s = settings(max_concurrency=1)
    backend = embedded_backend(s)
    calls = {"n": 0}
    net = backend.service.engine.networks
    original = net.condition

    async def counting(latents, poses):
        calls["n"] += 1
        time.sleep(0.05)  # slow enough to be cut off
        return await original(latents, poses)

    net.condition = counting
    with Gateway(create_app(backend, s)) as g:
        with httpx.stream("POST", g.url + "/v1/rollouts", json={"steps": 200}, timeout=60) as r:
            it = r.iter_lines()
            while not next(it).startswith("data:"):
                pass
            busy = httpx.post(g.url + "/v1/rollouts", json={"steps": 1})
            # Retry-After: when the rollout in flight is likely to end, from its pace (1 to 60 s)
            assert busy.status_code == 429 and 1 <= int(busy.headers["retry-after"]) <= 60
        # the client went away after the first frame: the rollout stops within a step or two
        deadline = time.time() + 10
        while time.time() < deadline and "disk_gateway_active_rollouts 1.0" in httpx.get(g.url + "/metrics").text:
            time.sleep(0.1)
        n = calls["n"]
        time.sleep(1.0)
        assert calls["n"] == n < 20, calls
        assert "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60).status_code == 200
        # a client of a non-streamed rollout that gives up cancels it too
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(g.url + "/v1/rollouts", json={"steps": 200, "stream": False}, timeout=1.0)
        deadline = time.time() + 10
        while time.time() < deadline and "disk_gateway_active_rollouts 1.0" in httpx.get(g.url + "/metrics").text:
            time.sleep(0.1)
        n = calls["n"]
        time.sleep(1.0)
        assert calls["n"] == n and "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
        assert 'disk_gateway_errors_total{kind="disconnected"} 2.0' in httpx.get(g.url + "/metrics").text


def test_sync_and_async_clients(gw):
    import asyncio

    from disk_client.gateway import AsyncGatewayClient, GatewayClient, GatewayError

    with GatewayClient(gw.url) as c:
        steps = list(c.stream_rollout(steps=2, seed=3, batch=2))
        assert [s.step for s in steps] == [0, 1] and steps[0].frames.shape == (2, 64, 128, 3)
        assert steps[0].trajectory.shape == (2, 15, 3) and c.ready()
        whole = c.rollout(steps=1, seed=3)
        assert whole[0].event.decisions.vision[0] == steps[0].event.decisions.vision[0]
        with pytest.raises(GatewayError, match="theta"):
            list(c.stream_rollout(steps=1, disk={"theta": -1}))

    async def go():
        async with AsyncGatewayClient(gw.url) as c:
            got = [s async for s in c.stream_rollout(steps=2, seed=3)]
            assert [s.step for s in got] == [0, 1] and await c.ready()
            with pytest.raises(GatewayError, match="max_skips"):
                [s async for s in c.stream_rollout(steps=1, disk={"max_skips": -1})]
            return got

    got = asyncio.run(go())
    assert got[0].event.decisions.vision[0] == steps[0].event.decisions.vision[0]


@pytest.mark.slow
def test_disk_client_cli_writes_the_same_files_as_disk_rollout(gw, tmp_path):
    from disk_client.cli import main

    out = tmp_path / "c"
    assert main(["rollout", "--url", gw.url, "--steps", "2", "--seed", "5", "--batch", "2", "--sample", "1",
                 "--theta", "0.02", "--out", str(out)]) == 0
    for name in ("poses.json", "summary.json", "trajectory.png", "skip_patterns/step_000.png", "frames/frame_001.png"):
        assert (out / name).exists(), name
    assert any((out / n).exists() for n in ("rollout.mp4", "rollout.gif"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["theta"] == 0.02 and summary["rollout_steps"] == 2
    with pytest.raises(SystemExit) as bad:  # refused by the wire model before anything is sent
        main(["rollout", "--url", gw.url, "--steps", "1", "--theta", "-1", "--out", str(tmp_path / "bad")])
    assert bad.value.code == 2
    assert main(["rollout", "--url", gw.url, "--steps", "1", "--scenario", "moon", "--out", str(tmp_path / "bad")]) == 1
    assert main(["rollout", "--url", gw.url, "--steps", "1", "--scenario", "braking", "--diffusion-steps", "5",
                 "--out", str(tmp_path / "braking"), "--no-video"]) == 0


def test_embedded_backend_runs_all_torch_work_on_one_engine_thread():
    """Model building, request preparation and every step on one thread (see EmbeddedBackend)."""
    s = settings()
    seen = set()

    def make():
        seen.add(threading.current_thread().name)
        return RolloutService(load_world_model("analytic").model, settings=s)

    backend = EmbeddedBackend.build(make)
    net = backend.service.engine.networks
    original_condition, original_prepare = net.condition, backend.service.prepare

    async def condition(latents, poses):
        seen.add(threading.current_thread().name)
        return await original_condition(latents, poses)

    def prepare(*a, **kw):
        seen.add(threading.current_thread().name)
        return original_prepare(*a, **kw)

    net.condition, backend.service.prepare = condition, prepare
    with Gateway(create_app(backend, s)) as g:
        assert httpx.post(g.url + "/v1/rollouts", json={"steps": 2, "stream": False}, timeout=60).status_code == 200
    assert len(seen) == 1 and next(iter(seen)).startswith("disk-engine"), seen


def test_a_rollout_failing_midway_ends_the_stream_with_an_error_event():
    s = settings()
    backend = embedded_backend(s)
    net = backend.service.engine.networks
    original = net.condition
    calls = {"n": 0}

    async def failing(latents, poses):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("MST exploded")
        return await original(latents, poses)

    net.condition = failing
    with Gateway(create_app(backend, s)) as g:
        events = sse_events(httpx.post(g.url + "/v1/rollouts", json={"steps": 5}, timeout=60).text)
        assert [e for e, _ in events] == ["frame", "frame", "error"]
        assert events[-1][1]["kind"] == "internal" and "MST exploded" in events[-1][1]["message"]
        assert events[-1][1]["steps_streamed"] == 2
        calls["n"] = -100
        whole = httpx.post(g.url + "/v1/rollouts", json={"steps": 1, "stream": False}, timeout=60)
        assert whole.status_code == 200  # still serving
        assert "disk_gateway_active_rollouts 0.0" in httpx.get(g.url + "/metrics").text
