"""Against a real Triton Inference Server (started and stopped here, on free loopback ports): the
analytic model's deployments (per branch and per evaluation), their rollouts against the embedded
engine, the settings, sessions, metrics and clients, and the requests they refuse. The tiny model's
and a small COND cache's deployments: test_triton_deployments.py."""

import json
import re
import time
from typing import get_args

import numpy as np
import pytest
import torch

pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
pytest.importorskip("tritonclient.grpc")

from disk.models import load_world_model  # noqa: E402
from disk.orchestration import replay_trace  # noqa: E402
from disk.world import Scene  # noqa: E402
from disk_client.protocol import DiskConfig, Policy  # noqa: E402
from disk_client.triton import RolloutError, assemble_trace, stream_rollout  # noqa: E402
from prom import metric, metrics  # noqa: E402
from triton_rollouts import assert_same, cond_cache, embedded, start  # noqa: E402

pytestmark = [pytest.mark.triton, pytest.mark.slow]


@pytest.fixture(scope="module")
def analytic_server(tmp_path_factory):
    server = start("analytic", tmp_path_factory)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def per_evaluation_server(tmp_path_factory):
    """The orchestrator sends one BLS request per computed diffusion step (triton_sampling)."""
    server = start("analytic", tmp_path_factory, "per_evaluation")
    yield server
    server.stop()


def test_stream_equals_the_embedded_engine_and_its_trace_replays(analytic_server):
    steps = list(
        stream_rollout(analytic_server.grpc_url, {"steps": 3, "seed": 5, "batch": 2, "trace": True, "trace_sample": 1})
    )
    local = embedded("analytic", 5, 2, 3, DiskConfig())
    assert_same(steps, local, atol=1e-5)
    assert steps[0].frames.shape == (2, 64, 128, 3) and steps[0].frames.dtype == np.uint8
    trace = assemble_trace(steps)
    assert trace["config"]["policy"] == "disk"
    report = replay_trace(trace)
    assert report.ok, report.mismatches[:3]
    assert report.decisions == 3 * 2 * 100


@pytest.mark.parametrize(
    "settings",
    [
        {"policy": "none", "diffusion_steps": 20},
        {"reuse": "linear", "theta": 0.05},
        {"policy": "uniform", "uniform_steps": 10, "gate": "none"},
        {"policy": "fixed", "budget": 9, "diffusion_steps": 30},
        {"policy": "magcache", "diffusion_steps": 30, "reuse": "taylor2"},
        {"policy": "error_control", "budget": 8, "diffusion_steps": 30, "threshold": 0.001},
        {"policy": "fixed", "budget": 9, "diffusion_steps": 30, "corrector": True},
        {"reuse": "linear", "theta": 0.05, "corrector": True},
    ],
)
def test_settings_reach_the_orchestrator(analytic_server, settings):
    steps = list(stream_rollout(analytic_server.grpc_url, {"steps": 2, "seed": 1, **settings}))
    local = embedded("analytic", 1, 1, 2, DiskConfig(**settings))
    assert_same(steps, local, atol=1e-5)


def test_cond_goes_to_each_branch_model_once_per_rollout_step(per_evaluation_server):
    before = metrics(per_evaluation_server)
    steps = list(stream_rollout(per_evaluation_server.grpc_url, {"steps": 2, "seed": 4, "batch": 2}))
    after = metrics(per_evaluation_server)
    assert_same(steps, embedded("analytic", 4, 2, 2, DiskConfig()), atol=1e-5)
    for model, b in (("trajdit", "trajectory"), ("visdit", "vision")):
        calls = sum(s.event.network_calls[b] for s in steps)
        got = {k: v - cond_cache(before, model)[k] for k, v in cond_cache(after, model).items()}
        # the first request of each rollout step stores both samples' rows, every later one hits
        assert got == {"store": 2 * 2, "hit": calls - 2, "miss": 0}, (model, got)
        n = metric(after, "nv_inference_request_success", model=model) - metric(
            before, "nv_inference_request_success", model=model
        )
        assert n == calls


def test_client_context_instead_of_a_scenario(analytic_server):
    scene = Scene(9)
    frames, poses = scene.context(index=9, frames=10)
    steps = list(
        stream_rollout(analytic_server.grpc_url, {"steps": 1, "seed": 9}, frames=frames[None], poses=poses[None])
    )
    local = embedded("analytic", 9, 1, 1, DiskConfig())
    assert_same(steps, local, atol=1e-5)


def test_a_sessions_second_request_is_seeded_from_the_first(analytic_server):
    url = analytic_server.grpc_url
    first = list(stream_rollout(url, {"steps": 2, "seed": 3, "session_id": "s-1"}))
    beta = first[-1].event.beta[0]
    second = list(stream_rollout(url, {"steps": 1, "seed": 3, "session_id": "s-1"}))
    assert second[0].event.warmup[0] == max(3, int(np.floor(0.5 * beta * 100)))
    assert second[0].event.theta[0] == 0.01 * (1 + beta)
    assert beta > 0.03  # so the seeding is visible
    # explicit summaries win over the server's session state
    zero = {"compute": 100, "skip": 0, "compute_ratio": 1.0, "safety_ratio": 0.0}
    third = list(
        stream_rollout(
            url, {"steps": 1, "seed": 3, "session_id": "s-1", "seed_states": [{"trajectory": zero, "vision": zero}]}
        )
    )
    assert third[0].event.warmup[0] == 3 and third[0].event.theta[0] == 0.01
    # a fresh session starts from the base values
    fresh = list(stream_rollout(url, {"steps": 1, "seed": 3, "session_id": "s-2"}))
    assert fresh[0].event.warmup[0] == 3


@pytest.mark.parametrize(
    "settings, needle",
    [
        ({"theta": -1.0}, "theta"),
        ({"policy": "fast"}, "policy"),
        ({"reuse": "cubic"}, "reuse"),
        ({"diffusion_steps": 0}, "diffusion_steps"),
        ({"diffusion_steps": 5000}, "diffusion_steps"),
        ({"max_skips": -1}, "max_skips"),
        ({"eps": "nan"}, "eps"),
        ({"gamma": -1.0}, "gamma"),
        ({"lambda": -1.0}, "lambda"),
        ({"gate": "both"}, "gate"),
        ({"steps": 0}, "steps"),
        ({"steps": 100000}, "steps: must be <= 200"),
        ({"batch": 0}, "batch"),
        ({"batch": 1000}, "batch: must be <= 16"),
        ({"seed": -1}, "seed"),
        ({"scenario": "moon"}, "scenario"),
        ({"warp": 3}, "warp"),
        ({"seed_states": "{not json"}, "seed_states"),
        ({"seed_states": "[]"}, "seed_states: expected 1"),
        ({"trace_sample": 3}, "trace_sample"),
        ({"uniform_steps": 101, "policy": "uniform"}, "uniform_steps"),
        ({"budget": 10}, "budget: policy disk does not take it"),
        ({"policy": "fixed", "threshold": "0.1"}, "threshold: policy fixed does not take it"),
        ({"policy": "error_control", "threshold": "nan"}, "threshold"),
        ({"policy": "teacache"}, "disk.policy: teacache needs probes"),
        ({"reuse": "taylor3"}, "reuse"),
        ({"policy": "none", "corrector": True}, "corrector: policy none does not take it"),
    ],
)
def test_bad_settings_get_invalid_arg_naming_the_field(analytic_server, settings, needle):
    with pytest.raises(RolloutError, match=re.escape(needle)):
        list(stream_rollout(analytic_server.grpc_url, {"steps": 1, **settings}, timeout=60))


def test_bad_context_tensors_and_the_server_keeps_serving(analytic_server):
    url = analytic_server.grpc_url
    frames, poses = Scene(0).context(index=9, frames=10)
    bad_poses = poses.copy()
    bad_poses[2, 1] = np.nan
    cases = [
        (frames[None, :5], poses[None, :5], "frames: expected shape"),
        (frames[None], bad_poses[None], "poses: must be finite"),
        (frames[None, :, :32], poses[None], "frames: expected shape"),
        (frames[None], poses[None].repeat(2, 0), "poses: expected shape"),
    ]
    for f, p, needle in cases:
        with pytest.raises(RolloutError, match=re.escape(needle)):
            list(stream_rollout(url, {"steps": 1}, frames=f, poses=p, timeout=60))
    ok = list(stream_rollout(url, {"steps": 1, "seed": 0}))
    assert len(ok) == 1


@pytest.mark.parametrize("sampling", ["per_branch", "per_evaluation"])
def test_metrics_move_and_skipped_steps_issue_no_network_request(analytic_server, per_evaluation_server, sampling):
    server = analytic_server if sampling == "per_branch" else per_evaluation_server
    before = metrics(server)
    steps = list(stream_rollout(server.grpc_url, {"steps": 2, "seed": 11, "batch": 2}))
    after = metrics(server)
    assert_same(steps, embedded("analytic", 11, 2, 2, DiskConfig()), atol=1e-5)
    computed = {b: sum(sum(s.event.evaluations[b]) for s in steps) for b in ("trajectory", "vision")}
    calls = {b: sum(s.event.network_calls[b] for s in steps) for b in ("trajectory", "vision")}
    for b in ("trajectory", "vision"):
        got = metric(after, "disk_network_evaluations_total", branch=b, decision="computed") - metric(
            before, "disk_network_evaluations_total", branch=b, decision="computed"
        )
        assert got == computed[b]
        skipped = metric(after, "disk_network_evaluations_total", branch=b, decision="skipped") - metric(
            before, "disk_network_evaluations_total", branch=b, decision="skipped"
        )
        assert skipped == 2 * 2 * 100 - computed[b]
        # under the request's step policy (disk, the default) only; every policy's probes exported, none made
        for policy in get_args(Policy):
            for d in ("computed", "skipped"):
                moved = metric(after, "disk_network_evaluations_total", branch=b, decision=d, policy=policy) - metric(
                    before, "disk_network_evaluations_total", branch=b, decision=d, policy=policy
                )
                assert moved == (computed[b] if d == "computed" else 2 * 2 * 100 - computed[b]) * (policy == "disk")
            assert f'disk_network_probes_total{{branch="{b}",policy="{policy}"}} 0' in after, (b, policy)
    # Triton's own counters: per evaluation, one request per call the sampler made, fewer than K per
    # step; per branch, one request per rollout step (both samples in it), whatever the calls inside
    for model, b in (("trajdit", "trajectory"), ("visdit", "vision")):
        n = metric(after, "nv_inference_request_success", model=model) - metric(
            before, "nv_inference_request_success", model=model
        )
        assert calls[b] < 2 * 100
        assert n == (calls[b] if sampling == "per_evaluation" else 2), (model, n, calls[b])
    assert metric(after, "disk_rollout_steps_total") - metric(before, "disk_rollout_steps_total") == 2
    assert (
        metric(after, "disk_rollout_step_duration_seconds_count")
        - metric(before, "disk_rollout_step_duration_seconds_count")
        == 2
    )
    assert metric(after, "disk_component_duration_seconds_count", component="vision") >= 2
    assert metric(after, "disk_active_rollouts") == 0
    assert metric(after, "disk_gate_triggers_total") >= metric(before, "disk_gate_triggers_total")


def test_disk_client_cli_straight_from_triton(analytic_server, tmp_path):
    from disk_client.cli import main

    out = tmp_path / "t"
    assert (
        main(
            ["rollout", "--triton", "--url", analytic_server.grpc_url, "--steps", "2", "--out", str(out), "--no-video"]
        )
        == 0
    )
    assert json.loads((out / "poses.json").read_text())["steps"][1]["step"] == 1


def test_async_client_streams_the_same_steps_and_closing_it_cancels(analytic_server):
    import asyncio

    from disk_client.triton import astream_rollout

    want = list(stream_rollout(analytic_server.grpc_url, {"steps": 2, "seed": 3, "batch": 2}))

    async def go():
        got = [s async for s in astream_rollout(analytic_server.grpc_url, {"steps": 2, "seed": 3, "batch": 2})]
        with pytest.raises(RolloutError) as bad:
            [s async for s in astream_rollout(analytic_server.grpc_url, {"steps": 1, "theta": -1.0})]
        before = metrics(analytic_server)
        steps = astream_rollout(analytic_server.grpc_url, {"steps": 200, "batch": 4})
        first = await steps.__anext__()
        await steps.aclose()
        return got, bad.value, before, first

    got, bad, before, first = asyncio.run(go())
    assert [s.event.decisions for s in got] == [s.event.decisions for s in want]
    assert all(np.array_equal(a.frames, b.frames) for a, b in zip(got, want))
    assert bad.invalid and "theta" in str(bad)
    assert first.step == 0
    deadline = time.time() + 20
    while metric(metrics(analytic_server), "disk_rollout_requests_total", outcome="cancelled") == metric(
        before, "disk_rollout_requests_total", outcome="cancelled"
    ):
        assert time.time() < deadline, "closing the async stream did not cancel the rollout"
        time.sleep(0.1)


def raw_rollout(url, settings, inputs):
    """A disk_rollout request with context tensors of any dtype and shape; the error it gets, or None."""
    import queue

    import tritonclient.grpc as grpcclient

    from disk_client.triton import error_of, parameters

    client = grpcclient.InferenceServerClient(url)
    results = queue.Queue()
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        tensors = []
        for name, arr, dtype in inputs:
            t = grpcclient.InferInput(name, list(arr.shape), dtype)
            t.set_data_from_numpy(arr)
            tensors.append(t)
        client.async_stream_infer(
            "disk_rollout", tensors, parameters=parameters(settings), enable_empty_final_response=True
        )
        while True:
            result, error = results.get(timeout=60)
            if error is not None:
                return error_of(error)
            if result.get_response().parameters.get("triton_final_response").bool_param:
                return None
    finally:
        client.stop_stream()
        client.close()


def test_battery_of_bad_requests_over_grpc(analytic_server):
    from hostile_cases import cases, flat

    url = analytic_server.grpc_url
    good = {"steps": 2, "seed": 3, "batch": 2, "diffusion_steps": 20, "theta": 0.05, "trace": True}
    before = list(stream_rollout(url, good))
    failures, n = [], 0
    for case in cases():
        if case.only == "http":
            continue
        n += 1
        try:
            list(stream_rollout(url, {"steps": 1, **flat(case.body)}, timeout=60))
            failures.append(f"{case.needle}: accepted")
            continue
        except RolloutError as e:
            msg = str(e)
            if not e.invalid:
                failures.append(f"{case.needle}: not INVALID_ARG: {msg[:200]}")
            elif case.flat_needle not in msg or (case.limit and case.limit not in msg):
                failures.append(f"{case.flat_needle!r} not in {msg[:300]!r}")
            elif re.search(r"[a-z_]\.\d", msg) or len(msg) > 4100:
                failures.append(f"{case.needle}: path or size: {msg[:200]}")
    # the context tensors
    frames, poses = Scene(0).context(index=9, frames=10)
    f, p = frames[None], poses[None].astype(np.float32)
    big = p.copy()
    big[0, 2, 0] = 1e5
    nan = p.copy()
    nan[0, 2, 1] = np.nan
    tensor_cases = [
        (
            {},
            [("FRAMES", f[:, :, :32, :32].copy(), "UINT8"), ("POSES", p, "FP32")],
            "frames: expected shape [B, 10, 64, 128, 3]",
        ),
        ({}, [("FRAMES", f[:, :5].copy(), "UINT8"), ("POSES", p[:, :5].copy(), "FP32")], "frames: expected shape"),
        ({}, [("FRAMES", f, "UINT8")], "frames and poses: pass both"),
        ({}, [("POSES", p, "FP32")], "frames and poses: pass both"),
        ({}, [("FRAMES", f, "UINT8"), ("POSES", nan, "FP32")], "poses: must be finite"),
        ({}, [("FRAMES", f, "UINT8"), ("POSES", big, "FP32")], "poses: must be within +-10000"),
        ({}, [("FRAMES", f, "UINT8"), ("POSES", p.repeat(2, 0), "FP32")], "poses: expected shape [1, 10, 3]"),
        ({}, [("FRAMES", f.repeat(17, 0), "UINT8"), ("POSES", p.repeat(17, 0), "FP32")], "frames: batch must be <= 16"),
        (
            {},
            [("FRAMES", f[:0].copy(), "UINT8"), ("POSES", p[:0].copy(), "FP32")],
            "frames: the batch must hold at least 1 sample",
        ),
        (
            {"batch": 1},
            [("FRAMES", f, "UINT8"), ("POSES", p, "FP32")],
            "batch: cannot be combined with a client context",
        ),
        ({"scenario": "left_curve"}, [("FRAMES", f, "UINT8"), ("POSES", p, "FP32")], "scenario: cannot be combined"),
        (
            {"scenario_seed": 4, "batch": 2},
            [("FRAMES", f, "UINT8"), ("POSES", p, "FP32")],
            "batch, scenario_seed: cannot be combined",
        ),
        ({"seed_states": "[]"}, [("FRAMES", f, "UINT8"), ("POSES", p, "FP32")], "seed_states: expected 1 entries"),
    ]
    for settings, inputs, needle in tensor_cases:
        n += 1
        err = raw_rollout(url, {"steps": 1, **settings}, inputs)
        if err is None or not err.invalid or needle not in str(err):
            failures.append(f"{needle!r}: got {err!r}")
    # what Triton itself refuses (data type, rank) never reaches the orchestrator: it names the input
    for inputs, needle in [
        ([("FRAMES", f.astype(np.float32), "FP32"), ("POSES", p, "FP32")], "FRAMES"),
        ([("FRAMES", f, "UINT8"), ("POSES", p.astype(np.float64), "FP64")], "POSES"),
        ([("FRAMES", f, "UINT8"), ("POSES", p[..., :2].copy(), "FP32")], "POSES"),
    ]:
        n += 1
        err = raw_rollout(url, {"steps": 1}, inputs)
        if err is None or needle not in str(err):
            failures.append(f"{needle!r}: got {err!r}")
    assert n >= 100
    assert not failures, f"{len(failures)} of {n} failed:\n" + "\n".join(failures[:40])
    # the server is healthy after, and rolls out exactly as before
    after = list(stream_rollout(url, good))
    assert len(after) == len(before) == 2
    for a, b in zip(after, before):
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.trajectory, b.trajectory)
        assert a.event.model_dump(exclude={"timings"}) == b.event.model_dump(exclude={"timings"})
        assert a.trace == b.trace
    ok = list(stream_rollout(url, {"steps": 1}, frames=f, poses=p))
    assert len(ok) == 1


def test_a_rollout_joined_by_another_mid_stream_and_both_equal_the_engine(analytic_server):
    """The orchestrator's BLS requests wait in its event loop (exec) while one rollout runs, and go
    by async_exec once a second one joins; both streams still equal the embedded engine."""
    import threading

    out, ends = {}, {}
    first_step = threading.Event()

    def run(seed, steps):
        got = []
        for s in stream_rollout(analytic_server.grpc_url, {"steps": steps, "seed": seed}):
            got.append(s)
            first_step.set()
        ends[seed] = time.monotonic()
        out[seed] = got

    a = threading.Thread(target=run, args=(7, 20))
    a.start()
    assert first_step.wait(120)
    b = threading.Thread(target=run, args=(8, 3))
    b.start()
    a.join(300)
    b.join(300)
    assert ends[8] < ends[7], "the second rollout did not run beside the first"
    assert_same(out[7], embedded("analytic", 7, 1, 20, DiskConfig()), atol=1e-5)
    assert_same(out[8], embedded("analytic", 8, 1, 3, DiskConfig()), atol=1e-5)


def sampling_inputs(model, branch, config, batch=1):
    """A whole-branch sampling request's tensors (disk_client.protocol) for the analytic model."""
    from disk.models.base import pack_cond
    from disk.orchestration.controller import seed_parameters

    g = torch.Generator().manual_seed(0)
    t, (n, c) = model.context_frames, model.vision_shape
    cond = model.condition(torch.randn(batch, t, n, c, generator=g), torch.zeros(batch, t, 3))
    shape = model.trajectory_shape if branch == "trajectory" else model.vision_shape
    tokens = model.traj_len if branch == "trajectory" else model.codec.tokens
    warmup, theta = seed_parameters(config, torch.zeros(batch, dtype=torch.float64))
    grid = model.time_grid(config.diffusion_steps, tokens)
    x = {
        "X": torch.randn(batch, *shape, generator=g).numpy(),
        "COND": pack_cond(cond).numpy(),
        "GRID": grid.reshape(1, -1).repeat(batch, 1).numpy(),
        "WARMUP": warmup.reshape(batch, 1).numpy(),
        "THETA": theta.reshape(batch, 1).numpy(),
        "SAMPLER": np.array([[config.model_dump_json(by_alias=True).encode()]] * batch, dtype=np.object_),
    }
    if branch == "vision":
        x["POSE"] = np.zeros((batch, 3), dtype=np.float32)
    return x, cond, grid, warmup, theta


def infer_raw(url, model, arrays, outputs):
    from disk.triton.direct import infer

    return infer(url, model, arrays, outputs)  # the branch models are decoupled: over a stream


@pytest.mark.parametrize("branch, model", [("trajectory", "trajdit"), ("vision", "visdit")])
def test_a_branch_models_sampling_equals_the_embedded_one(analytic_server, branch, model):
    from disk.orchestration import LocalNetworks, run_sync
    from disk.orchestration.controller import BranchRecord
    from disk.orchestration.rollout import BranchSampling

    m = load_world_model("analytic").model
    config = DiskConfig(diffusion_steps=30, theta=0.05)
    arrays, cond, grid, warmup, theta = sampling_inputs(m, branch, config, batch=2)
    got = infer_raw(analytic_server.grpc_url, model, arrays, ["SAMPLE", "RECORD", "CONTROLLER_S"])
    plan = BranchSampling(branch, config, warmup, theta, grid)
    pose = torch.zeros(2, 3) if branch == "vision" else None
    want = run_sync(LocalNetworks(m).sample(plan, torch.from_numpy(arrays["X"]), cond, pose))
    assert np.abs(got["SAMPLE"] - want.x.numpy()).max() <= 1e-5
    rec = BranchRecord.unpack(torch.from_numpy(got["RECORD"].copy()))
    assert torch.equal(rec.decisions, want.record.decisions) and 0 < int(rec.decisions.sum()) < 2 * 30
    assert got["CONTROLLER_S"].shape == (2, 1) and float(got["CONTROLLER_S"][0, 0]) >= 0


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda a: a.update(SAMPLER=np.array([[b"{not json"]], dtype=np.object_)), "SAMPLER"),
        (lambda a: a.update(SAMPLER=np.array([[b'{"theta": -1}']], dtype=np.object_)), "theta"),
        (lambda a: a.update(GRID=a["GRID"][:, :-1].copy()), "GRID: expected shape [batch, 31]"),
        (lambda a: a.update(GRID=np.full_like(a["GRID"], np.nan)), "GRID: must be finite"),
        (lambda a: a.update(WARMUP=-a["WARMUP"] - 1), "WARMUP: must be >= 0"),
        (
            lambda a: a.update(THETA=a["THETA"].astype(np.float32)),
            "'THETA' data-type is 'FP32', but model 'visdit' expects 'FP64'",
        ),  # Triton's own check
        (lambda a: a.pop("COND"), "COND: missing input"),
        (lambda a: a.pop("GRID"), "GRID: missing input"),
        (lambda a: a.update(FORCE=np.zeros((1, 7), dtype=bool)), "FORCE: expected shape [batch, 30]"),
        (lambda a: a.update(THREADS=np.array([[-1]], dtype=np.int64)), "THREADS: must be in [0, 256]"),
        (lambda a: a.update(THREADS=np.array([[100000]], dtype=np.int64)), "THREADS: must be in [0, 256]"),
    ],
)
def test_bad_sampling_requests_get_invalid_arg_naming_the_field(analytic_server, change, needle):
    from tritonclient.utils import InferenceServerException

    m = load_world_model("analytic").model
    arrays = sampling_inputs(m, "vision", DiskConfig(diffusion_steps=30), batch=1)[0]
    change(arrays)
    with pytest.raises(InferenceServerException) as e:
        infer_raw(analytic_server.grpc_url, "visdit", arrays, ["SAMPLE"])
    # (a decoupled model's error comes back on the gRPC stream, which carries its message, not its code;
    # Triton's own checks, before the model, do carry it)
    assert needle in e.value.message(), e.value.message()
    assert e.value.status() in (None, "StatusCode.INVALID_ARGUMENT"), e.value.status()
    # the model keeps serving (and takes a thread count for the sampling)
    good = sampling_inputs(m, "vision", DiskConfig(diffusion_steps=5), batch=1)[0]
    good["THREADS"] = np.array([[1]], dtype=np.int64)
    assert infer_raw(analytic_server.grpc_url, "visdit", good, ["SAMPLE"])["SAMPLE"].shape == (1, *m.vision_shape)
