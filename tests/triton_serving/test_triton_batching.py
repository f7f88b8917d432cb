"""Continuous batching inside the Triton branch models (issue 27), against a real tritonserver
(analytic model): concurrent samplings share each diffusion step's network call and each equals what
it gives alone; a CANCEL stops one sampling within its branch while the others go on; past
``branch_max_queue`` a request is refused with UNAVAILABLE naming the setting; rollouts through the
orchestrator batch in the branch models and equal the embedded engine."""

import threading
import time

import numpy as np
import pytest
import torch

pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
pytest.importorskip("tritonclient.grpc")

from disk.models import load_world_model  # noqa: E402
from disk.orchestration import LocalNetworks, run_sync  # noqa: E402
from disk.orchestration.controller import BranchRecord, seed_parameters  # noqa: E402
from disk.orchestration.rollout import BranchSampling  # noqa: E402
from disk.triton import protocol as P  # noqa: E402
from disk.triton.launcher import TritonServer  # noqa: E402
from disk_client import protocol as wire  # noqa: E402
from disk_client.protocol import DiskConfig  # noqa: E402
from disk_client.triton import stream_rollout  # noqa: E402
from prom import metric, metrics  # noqa: E402

pytestmark = [pytest.mark.triton, pytest.mark.slow]


def start(tmp_path_factory, **env):
    log = tmp_path_factory.mktemp("triton") / "triton.log"
    return TritonServer.on_free_ports(log_file=log, env={"DISK_MODEL": "analytic", **env}).start(timeout=180)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start(tmp_path_factory)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def model():
    return load_world_model("analytic").model


def sampling(model, config, seed, ticket=None):
    """A vision sampling request's arrays and what it gives alone (LocalNetworks in process)."""
    from disk.models.base import pack_cond

    g = torch.Generator().manual_seed(seed)
    t, (n, c) = model.context_frames, model.vision_shape
    cond = model.condition(torch.randn(1, t, n, c, generator=g), torch.zeros(1, t, 3))
    warmup, theta = seed_parameters(config, torch.zeros(1, dtype=torch.float64))
    grid = model.time_grid(config.diffusion_steps, model.codec.tokens)
    x = torch.randn(1, n, c, generator=g)
    pose = torch.randn(1, 3, generator=g) * 0.1
    arrays = {
        "X": x.numpy(),
        "COND": pack_cond(cond).numpy(),
        "POSE": pose.numpy(),
        "GRID": grid.reshape(1, -1).numpy(),
        "WARMUP": warmup.reshape(1, 1).numpy(),
        "THETA": theta.reshape(1, 1).numpy(),
        "SAMPLER": np.array([[config.model_dump_json(by_alias=True).encode()]], dtype=np.object_),
    }
    if ticket is not None:
        arrays["TICKET"] = np.array([[ticket]], dtype=np.int64)
    plan = BranchSampling("vision", config, warmup, theta, grid)
    return arrays, lambda: run_sync(LocalNetworks(model).sample(plan, x, cond, pose))


def send(url, name, arrays, outputs=("SAMPLE", "RECORD")):
    """One request to a decoupled model over its own gRPC stream: {output: array}, or the error."""
    from disk.triton.direct import infer

    try:
        return infer(url, name, arrays, outputs, timeout_s=300)
    except Exception as e:  # noqa: BLE001 - the test reads it
        return e


def concurrently(fns):
    out = [None] * len(fns)
    start = threading.Barrier(len(fns))

    def run(i):
        start.wait()
        t0 = time.perf_counter()
        out[i] = (fns[i](), time.perf_counter() - t0)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(fns))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(600)
    return out


def moved(before, after, name, **labels):
    return metric(after, name, **labels) - metric(before, name, **labels)


def test_concurrent_samplings_share_each_steps_network_call_and_each_equals_alone(server, model):
    config = DiskConfig(diffusion_steps=1000, policy="none")
    requests = [sampling(model, config, seed) for seed in range(4)]
    before = metrics(server)
    got = concurrently([lambda a=a: send(server.grpc_url, P.VISDIT_MODEL, a) for a, _ in requests])
    after = metrics(server)
    for (out, _), (_, alone) in zip(got, requests):
        assert isinstance(out, dict), out
        want = alone()
        assert np.abs(out["SAMPLE"] - want.x.numpy()).max() <= 1e-5
        rec = BranchRecord.unpack(torch.from_numpy(out["RECORD"].copy()))
        assert torch.equal(rec.decisions, want.record.decisions)
    calls = moved(before, after, "disk_branch_network_calls_total", model="visdit")
    samples = moved(before, after, "disk_branch_network_samples_total", model="visdit")
    # 4 x 1000 evaluations of one sample each, in far fewer calls than 4000: the samplings shared them
    assert samples == 4 * 1000, samples
    assert calls < 0.6 * samples, (calls, samples)
    assert moved(before, after, "disk_branch_requests_total", model="visdit", outcome="ok") == 4
    assert metric(after, "disk_branch_requests_in_flight", model="visdit") == 0
    assert moved(before, after, "disk_branch_queue_seconds_count", model="visdit") == 4


def test_a_cancel_stops_one_sampling_within_its_branch_and_the_other_goes_on(server, model):
    config = DiskConfig(diffusion_steps=1000, policy="none")
    victim, _ = sampling(model, config, 10, ticket=77)
    other, alone = sampling(model, config, 11, ticket=78)
    before = metrics(server)

    def cancel_soon():
        time.sleep(0.3)
        return send(server.grpc_url, P.VISDIT_MODEL, {"CANCEL": np.array([[77]], dtype=np.int64)}, outputs=())

    (a, ta), (b, tb), (c, _) = concurrently(
        [
            lambda: send(server.grpc_url, P.VISDIT_MODEL, victim),
            lambda: send(server.grpc_url, P.VISDIT_MODEL, other),
            cancel_soon,
        ]
    )
    assert c == {}, c  # the CANCEL request itself is answered, empty
    assert isinstance(a, Exception) and P.SAMPLING_CANCELLED in a.message(), a
    assert isinstance(b, dict), b
    assert np.abs(b["SAMPLE"] - alone().x.numpy()).max() <= 1e-5
    assert ta < tb, (ta, tb)  # it stopped before the end of its K steps
    after = metrics(server)
    assert moved(before, after, "disk_branch_requests_total", model="visdit", outcome="cancelled") == 1
    # a CANCEL for a sampling that is gone (or never was) is answered too, and changes nothing
    assert send(server.grpc_url, P.VISDIT_MODEL, {"CANCEL": np.array([[77]], dtype=np.int64)}, outputs=()) == {}


def test_past_branch_max_queue_a_request_is_refused_naming_the_setting(tmp_path_factory, model):
    small = start(tmp_path_factory, DISK_BRANCH_MAX_QUEUE="1")
    try:
        long, _ = sampling(model, DiskConfig(diffusion_steps=1000, policy="none"), 20)
        short, alone = sampling(model, DiskConfig(diffusion_steps=10), 21)

        def second():
            time.sleep(0.3)
            return send(small.grpc_url, P.VISDIT_MODEL, short)

        (a, _), (b, _) = concurrently([lambda: send(small.grpc_url, P.VISDIT_MODEL, long), second])
        assert isinstance(a, dict), a
        assert isinstance(b, Exception), b
        assert P.BRANCH_BUSY in b.message() and "branch_max_queue=1" in b.message(), b.message()
        assert metric(metrics(small), "disk_branch_requests_total", model="visdit", outcome="rejected") == 1
        # the model goes on serving, and the refused request succeeds once there is room
        again = send(small.grpc_url, P.VISDIT_MODEL, short)
        assert isinstance(again, dict) and np.abs(again["SAMPLE"] - alone().x.numpy()).max() <= 1e-5
    finally:
        small.stop()


def embedded(seed, steps, config):
    from disk.orchestration import RolloutEngine
    from disk.world.contexts import scene_contexts

    m = load_world_model("analytic").model
    frames, poses = scene_contexts([seed], m.codec.image_size, m.context_frames)
    engine = RolloutEngine(m)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), [seed])
    return engine.run(state, config, steps)


def test_concurrent_rollouts_batch_in_the_branch_models_and_each_equals_the_engine(server):
    settings = {"steps": 2, "diffusion_steps": 200}  # (flat: request parameters)
    before = metrics(server)
    got = concurrently([lambda s=s: list(stream_rollout(server.grpc_url, {**settings, "seed": s})) for s in range(4)])
    after = metrics(server)
    for seed, (steps, _) in enumerate(got):
        want = embedded(seed, 2, DiskConfig(diffusion_steps=200))
        assert [s.step for s in steps] == [0, 1]
        for r, e in zip(steps, want):
            assert np.abs(r.trajectory - e.trajectory.numpy()).max() <= 1e-5
            for b in ("trajectory", "vision"):
                assert r.event.decisions[b] == [
                    "".join("C" if m else "S" for m in col) for col in e.records[b].decisions.T.tolist()
                ]
    for name in ("trajdit", "visdit"):
        calls = moved(before, after, "disk_branch_network_calls_total", model=name)
        samples = moved(before, after, "disk_branch_network_samples_total", model=name)
        assert calls < samples, (name, calls, samples)  # some calls evaluated more than one rollout's sample


def test_a_rollout_cancelled_within_a_branch_stops_there_and_the_other_goes_on(server):
    import tritonclient.grpc as grpcclient

    from disk_client.triton import parameters

    before = metrics(server)
    other: list = []
    runner = threading.Thread(
        target=lambda: other.extend(
            stream_rollout(server.grpc_url, {"steps": 2, "seed": 5, "diffusion_steps": 1000, "policy": "none"})
        )
    )
    runner.start()
    client = grpcclient.InferenceServerClient(server.grpc_url)
    client.start_stream(callback=lambda result, error: None)
    try:
        client.async_stream_infer(
            wire.ROLLOUT_MODEL,
            [],
            parameters=parameters({"steps": 3, "seed": 6, "diffusion_steps": 1000, "policy": "none"}),
            request_id="cancel-in-branch",
        )
        time.sleep(1.0)  # within its first step's branches (each about a second here)
        client.stop_stream(cancel_requests=True)
    finally:
        client.close()
    runner.join(300)
    assert [s.step for s in other] == [0, 1]
    deadline = time.time() + 30
    while True:
        after = metrics(server)
        cancelled = sum(
            moved(before, after, "disk_branch_requests_total", model=m, outcome="cancelled")
            for m in ("trajdit", "visdit")
        )
        if cancelled or time.time() > deadline:
            break
        time.sleep(0.2)
    assert cancelled == 1, "the rollout's branch sampling was not stopped within its branch"
    assert moved(before, after, "disk_rollout_requests_total", outcome="cancelled") == 1


def test_the_network_models_share_which_of_them_computes(tmp_path):
    """disk.triton.cores: each model's slot, seen by the others; unshared, the others count as busy."""
    from disk.triton.cores import CoreShare

    path = tmp_path / "cores"
    traj, vis = CoreShare("trajectory", path), CoreShare("vision", path)
    assert not traj.others_busy() and not vis.others_busy()
    vis.set_busy(True)
    assert traj.others_busy() and not vis.others_busy()
    vis.set_busy(False)
    assert not traj.others_busy()
    traj.close()
    assert not path.exists()
    vis.set_busy(True)  # the others keep their mapping
    assert not vis.others_busy()
    vis.close()
    nowhere = CoreShare("mst", tmp_path / "no" / "such" / "dir")
    assert not nowhere.shared and nowhere.others_busy()
