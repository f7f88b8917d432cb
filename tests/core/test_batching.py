"""Continuous batching in the embedded engine (disk.orchestration.batching): concurrent rollouts
batched at each diffusion step equal the same rollouts run alone; joining, cancelling and failing
rollouts leave the others undisturbed; the gateway's embedded backend serves concurrent streams
batched.

Tolerance: the CPU's matrix kernels are not batch-invariant (a 2-D linear of 1 or 2 rows takes
another kernel path than one of more rows; see the batching module), so a merged evaluation differs
from one alone in the last bits of float32. Decisions (both branches, every diffusion step) are
compared exactly, as are the network call counts and beta; latents and trajectories within
``ATOL`` (observed: up to 2e-6 over 2 steps of K = 6), trajectories within ``TRAJ_ATOL`` (m and deg; observed: up to
4.3e-4 deg at the 3 s horizon of the second step: the shipped TrajDiT reads the context motions' frame-to-frame changes
in units of about 1 cm and 0.1 deg (``traj_motion``), so a last-bit difference in a step's first pose reaches the next
step's trajectory amplified; 1.4e-6 before it did); frames (uint8) within one level of rounding.
"""

from __future__ import annotations

import asyncio
import threading
import time

import httpx
import pytest
import torch

from disk.models.registry import load_world_model
from disk.orchestration import Cancelled
from disk.orchestration.batching import Batcher, BatchingNetworks
from disk.service import RolloutService
from disk.settings import Settings
from disk_client.protocol import DiskConfig, RolloutRequest

ATOL = 1e-4  # latents, batched vs alone (float32, batch-dependent CPU kernels)
TRAJ_ATOL = 2e-3  # trajectories [m, deg], batched vs alone (the motion input amplifies last-bit differences)
K = 6  # diffusion steps: quick


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return load_world_model("tiny").model


def settings(**kw) -> Settings:
    return Settings(model="tiny", **kw)


def request(seed: int, policy: str = "disk", steps: int = 2, k: int = K, **disk) -> RolloutRequest:
    cfg = {"policy": policy, "diffusion_steps": k, "warmup": min(2, k), **disk}
    if policy == "uniform":
        cfg["uniform_steps"] = max(1, k // 2)
    return RolloutRequest(steps=steps, seed=seed, disk=DiskConfig(**cfg))


def alone(model, req: RolloutRequest) -> list:
    """The rollout run alone, on the serial engine."""
    svc = RolloutService(model, settings=settings())
    state = svc.prepare(req)
    from disk.orchestration import run_sync

    agen = svc.astream(req, state)
    out = []
    while True:
        try:
            out.append(run_sync(agen.__anext__()))
        except StopAsyncIteration:
            return out


class Collector:
    """What one rollout in the batcher emitted."""

    def __init__(self) -> None:
        self.items: list = []
        self.end: list = []
        self.done = threading.Event()

    def __call__(self, kind, value) -> None:
        if kind == "item":
            self.items.append(value)
            return
        self.end.append((kind, value))
        self.done.set()


def batched_service(model) -> tuple[RolloutService, Batcher]:
    svc = RolloutService(model, settings=settings())
    svc.engine.networks = BatchingNetworks(svc.engine.networks)
    return svc, Batcher(name="disk-engine-test")


def add(batcher: Batcher, svc: RolloutService, req: RolloutRequest, cancelled=None) -> Collector:
    c = Collector()
    state = batcher.submit(svc.prepare, req).result()
    batcher.add(svc.astream(req, state, cancelled=cancelled), c)
    return c


def start_together(batcher: Batcher, svc: RolloutService, reqs, states=None) -> list[Collector]:
    """Add the rollouts while the engine thread is held, so that they start in the same rollout step."""
    hold = threading.Event()
    batcher.submit(hold.wait)
    try:
        states = states if states is not None else [svc.prepare(r) for r in reqs]
        cs = [Collector() for _ in reqs]
        for r, st, c in zip(reqs, states, cs):
            batcher.add(svc.astream(r, st), c)
    finally:
        hold.set()
    return cs


def assert_same(batched: list, ref: list) -> None:
    assert len(batched) == len(ref)
    for a, b in zip(batched, ref):
        assert a.step == b.step
        for branch in ("trajectory", "vision"):
            ra, rb = a.records[branch], b.records[branch]
            assert torch.equal(ra.decisions, rb.decisions), (branch, a.step)
            assert torch.equal(ra.safety, rb.safety), (branch, a.step)
            torch.testing.assert_close(ra.diffs, rb.diffs, rtol=1e-3, atol=1e-6)
        assert a.network_calls == b.network_calls
        torch.testing.assert_close(a.latents, b.latents, rtol=0, atol=ATOL)
        torch.testing.assert_close(a.trajectory, b.trajectory, rtol=0, atol=TRAJ_ATOL)
        assert int((a.frames.to(torch.int16) - b.frames.to(torch.int16)).abs().max()) <= 1
        torch.testing.assert_close(a.beta, b.beta, rtol=0, atol=0)


def wait_all(collectors, timeout=300) -> None:
    for c in collectors:
        assert c.done.wait(timeout), "a rollout did not finish"


def together_equal_each_alone(model, reqs):
    """Run ``reqs`` batched, started together; each ends normally and equals the rollout run alone.
    Returns the collectors and the batcher's call statistics."""
    refs = [alone(model, r) for r in reqs]
    svc, batcher = batched_service(model)
    try:
        cs = start_together(batcher, svc, reqs)
        wait_all(cs)
    finally:
        batcher.shutdown()
    for c, ref in zip(cs, refs):
        assert c.end == [("end", None)]
        assert_same(c.items, ref)
    return cs, batcher.stats


@pytest.mark.slow
def test_concurrent_rollouts_batched_equal_each_alone_and_share_each_network_call(model):
    reqs = [request(1, "disk"), request(2, "none"), request(3, "uniform"), request(4, "disk", theta=0.05, max_skips=2)]
    cs, st = together_equal_each_alone(model, reqs)
    per_rollout = {b: sum(s.network_calls[b] for c in cs for s in c.items) for b in ("trajectory", "vision")}
    # merged: per rollout step one MST call and one decoder call for all four
    assert st.calls["condition"] == 2 and st.merged["condition"] == 8
    assert st.calls["decode"] == 2 and st.merged["decode"] == 8
    for b in ("trajectory", "vision"):
        assert st.merged[b] == per_rollout[b]
        # one call per diffusion step at most (policy none computes every step of its branch)
        assert st.calls[b] == 2 * K, (b, st.calls[b])
    # the histogram of merged batch sizes: each MST and decoder call carried all four samples, and
    # per network the histogram adds up to the calls and the samples counted
    assert st.sizes["condition"] == {4: 2} and st.sizes["decode"] == {4: 2}
    for kind in ("condition", "trajectory", "vision", "decode"):
        assert sum(st.sizes[kind].values()) == st.calls[kind]
        assert sum(n * c for n, c in st.sizes[kind].items()) == st.samples[kind]
    assert st.sizes["vision"][4] >= 1  # a step where all four computed
    summary = st.summary()
    assert summary["sizes"]["condition"] == {"4": 2} and summary["jobs"] >= 1


@pytest.mark.slow
def test_rollouts_with_different_diffusion_steps_and_batches_share_a_batch(model):
    reqs = [request(5, "disk", k=4), request(6, "none", k=8), request(7, "disk", k=6).model_copy(update={"batch": 2})]
    _, st = together_equal_each_alone(model, reqs)
    assert st.calls["vision"] == 2 * 8  # the longest branch sets the pace


@pytest.mark.slow
def test_a_rollout_joins_midway_and_catches_up_within_its_first_step(model):
    first, late = request(11, "disk", steps=3), request(12, "none", steps=2)
    refs = [alone(model, first), alone(model, late)]
    svc, batcher = batched_service(model)
    try:
        c1 = add(batcher, svc, first)
        while not c1.items:  # the first one is into its second rollout step
            time.sleep(0.01)
        c2 = add(batcher, svc, late)
        wait_all([c1, c2])
    finally:
        batcher.shutdown()
    assert c1.end == c2.end == [("end", None)]
    assert_same(c1.items, refs[0])
    assert_same(c2.items, refs[1])
    st = batcher.stats
    # it joined in the middle of the first one's second step: its MST and TrajDiT calls ran while
    # the first one's VisDiT calls waited, then their VisDiT calls merged, and their later steps too
    assert st.merged["vision"] > st.calls["vision"] and st.merged["condition"] > st.calls["condition"]


@pytest.mark.slow
def test_a_cancelled_rollout_leaves_and_the_others_go_on(model):
    reqs = [request(21, "disk", steps=3), request(22, "disk", steps=3), request(23, "none", steps=3)]
    refs = [alone(model, reqs[0]), alone(model, reqs[2])]
    svc, batcher = batched_service(model)
    stop = threading.Event()
    try:
        c1 = add(batcher, svc, reqs[0])
        c2 = add(batcher, svc, reqs[1], cancelled=stop.is_set)
        c3 = add(batcher, svc, reqs[2])
        while not c2.items:
            time.sleep(0.01)
        stop.set()
        wait_all([c1, c2, c3])
    finally:
        batcher.shutdown()
    ((kind, err),) = c2.end
    assert kind == "error" and isinstance(err, Cancelled) and len(c2.items) < 3
    assert_same(c1.items, refs[0])
    assert_same(c3.items, refs[1])


class FailingNetworks:
    """Wraps networks: a VisDiT evaluation of any sample whose pose is NaN fails (as a network fails
    on input it cannot take); the others evaluate as usual."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.failed = 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    async def vision(self, x, t, cond, pose):
        if bool(torch.isnan(pose).any()):
            self.failed += 1
            raise RuntimeError("VisDiT: NaN pose")
        return await self.inner.vision(x, t, cond, pose)


@pytest.mark.slow
def test_a_failing_rollout_does_not_break_the_others(model):
    reqs = [request(31, "disk"), request(32, "none"), request(33, "disk")]
    refs = [alone(model, reqs[0]), alone(model, reqs[2])]
    svc = RolloutService(model, settings=settings())
    failing = FailingNetworks(svc.engine.networks)
    svc.engine.networks = BatchingNetworks(failing)
    batcher = Batcher(name="disk-engine-test")
    try:
        states = [svc.prepare(r) for r in reqs]
        # rollout 1's context is NaN, so is its first predicted pose: the merged VisDiT call fails,
        # each call is then retried on its own, and only rollout 1's fails
        states[1].latents = torch.full_like(states[1].latents, float("nan"))
        cs = start_together(batcher, svc, reqs, states)
        wait_all(cs)
    finally:
        batcher.shutdown()
    ((kind, err),) = cs[1].end
    assert kind == "error" and "NaN pose" in str(err) and cs[1].items == []
    assert failing.failed >= 2  # the merged call, then rollout 1's own
    assert cs[0].end == cs[2].end == [("end", None)]
    assert_same(cs[0].items, refs[0])
    assert_same(cs[2].items, refs[1])


def test_the_batcher_runs_submitted_work_and_a_foreign_await_fails_only_that_rollout(model):
    _, batcher = batched_service(model)

    async def foreign():
        await asyncio.sleep(0)  # not a network call of the batcher
        yield 1

    try:
        assert batcher.submit(threading.current_thread).result().name == "disk-engine-test"
        c = Collector()
        batcher.add(foreign(), c)
        assert c.done.wait(30)
        ((kind, err),) = c.end
        assert kind == "error" and "not a network call of the batcher" in str(err)
    finally:
        batcher.shutdown()
    with pytest.raises(RuntimeError, match="shut down"):
        batcher.submit(print)


# -- the gateway --------------------------------------------------------------------------------


async def _streams(app, bodies: list[dict]) -> list[list[dict]]:
    import json

    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://gw", timeout=300) as client:

        async def one(body):
            events = []
            async with client.stream(
                "POST", "/v1/rollouts", json=body, headers={"accept": "application/x-ndjson"}
            ) as r:
                assert r.status_code == 200, await r.aread()
                async for line in r.aiter_lines():
                    if line.strip():
                        events.append(json.loads(line))
            return events

        return await asyncio.gather(*(one(b) for b in bodies))


def test_a_failing_round_fails_its_rollouts_and_the_engine_thread_goes_on(model):
    """A fault outside any rollout's coroutine (here its ``emit`` raises) fails the rollouts of that
    round instead of ending the engine thread, which would leave every stream waiting forever."""
    svc, batcher = batched_service(model)
    try:
        errors: list = []
        done = threading.Event()

        def broken(kind, value):
            if kind == "item":
                raise RuntimeError("emit broke")
            errors.append((kind, value))
            done.set()

        state = batcher.submit(svc.prepare, request(31, "none", steps=1)).result()
        batcher.add(svc.astream(request(31, "none", steps=1), state), broken)
        assert done.wait(120), "the rollout of the failed round was not told"
        assert errors[0][0] == "error" and "emit broke" in str(errors[0][1])
        # the engine thread still runs submitted work and new rollouts
        assert batcher.submit(lambda: 41).result(timeout=60) == 41
        req = request(32, "disk", steps=1)
        c = add(batcher, svc, req)
        wait_all([c])
        assert c.end == [("end", None)]
        assert_same(c.items, alone(model, req))
    finally:
        batcher.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("batching", [True, False])
def test_gateway_embedded_backend_serves_concurrent_streams(model, batching):
    from disk.gateway.app import create_app
    from disk.gateway.backends import EmbeddedBackend

    s = settings(batching=batching)
    backend = EmbeddedBackend(RolloutService(model, settings=s))
    assert backend.batching is batching
    bodies = [
        {"steps": 2, "seed": 40 + i, "disk": {"policy": p, "diffusion_steps": K, "warmup": 2}}
        for i, p in enumerate(("disk", "none", "disk"))
    ]
    app = create_app(backend, s)
    try:
        got = asyncio.run(_streams(app, bodies))
    finally:
        asyncio.run(backend.close())
    for body, events in zip(bodies, got):
        steps = [e for e in events if e["event"] == "frame"]
        assert [e["step"] for e in steps] == [0, 1], [e["event"] for e in events]
        ref = alone(model, RolloutRequest(**body))
        for e, r in zip(steps, ref):  # decisions as the rollout alone makes them
            for b in ("trajectory", "vision"):
                assert e["decisions"][b] == [
                    "".join("C" if m else "S" for m in col) for col in r.records[b].decisions.T.tolist()
                ]
            torch.testing.assert_close(
                torch.tensor(e["trajectory"], dtype=torch.float64),
                r.trajectory.to(torch.float64),
                rtol=0,
                atol=TRAJ_ATOL,
            )
        assert events[-1]["event"] == "summary"
    if batching:
        st = backend._executor.stats
        assert st.merged["condition"] > st.calls["condition"], st  # the streams were batched
    stats = backend.engine_stats()  # what the gateway logs when it stops (None on a plain thread pool)
    if batching:
        assert stats is not None and stats["batching"] is True and stats["jobs"] >= len(bodies), stats
        assert sum(stats["sizes"]["condition"].values()) == stats["calls"]["condition"]
    else:
        assert stats is None


def test_engine_stats_count_serving_not_loading_the_model(model):
    from disk.gateway.backends import EmbeddedBackend

    backend = EmbeddedBackend.build(lambda: RolloutService(model, settings=settings(batching=True)))
    try:
        stats = backend.engine_stats()
        assert stats is not None and stats["batching"] is True
        assert stats["jobs"] == 0 and stats["jobs_s"] == 0.0  # building the service is not counted
        assert all(n == 0 for n in stats["calls"].values())
    finally:
        asyncio.run(backend.close())


def test_the_engine_leaves_a_busy_render_a_core(model):
    """``share_cores``: while ``busy()`` (the gateway: a scenario rendering), submitted work and merged
    network calls run on one torch thread fewer than the engine thread's own; after it, on its own."""
    from disk.orchestration.rollout import LocalNetworks

    busy = threading.Event()
    seen: list[tuple[bool, int]] = []

    class Recording(LocalNetworks):
        async def vision(self, x, t, cond, pose):
            seen.append((busy.is_set(), torch.get_num_threads()))
            if len(seen) == 2:
                busy.set()  # a render starts: the next calls leave it a core
            return await super().vision(x, t, cond, pose)

    svc = RolloutService(model, Recording(model), settings=settings())
    svc.engine.networks = BatchingNetworks(svc.engine.networks)
    batcher = Batcher(name="disk-engine-test")
    try:
        batcher.submit(torch.set_num_threads, 2).result()
        batcher.share_cores(busy.is_set)
        assert batcher.submit(torch.get_num_threads).result() == 2
        busy.set()
        assert batcher.submit(torch.get_num_threads).result() == 1
        busy.clear()
        assert batcher.submit(torch.get_num_threads).result() == 2
        c = add(batcher, svc, request(0, policy="none", steps=1))
        wait_all([c])
        assert c.end == [("end", None)]
        assert seen[:2] == [(False, 2), (False, 2)] and seen[2:] and all(s == (True, 1) for s in seen[2:])
    finally:
        batcher.shutdown()


@pytest.mark.parametrize("batching", [True, False])
def test_only_the_batched_backend_leaves_a_render_a_core(model, batching):
    from disk.gateway.backends import EmbeddedBackend

    backend = EmbeddedBackend.build(
        lambda: RolloutService(model, settings=settings(batching=batching, render_process=False))
    )
    try:
        busy = backend._executor._busy
        assert (busy is not None) == batching  # the serial engine's job is a whole rollout step
    finally:
        asyncio.run(backend.close())


@pytest.mark.slow
def test_the_step_policies_beside_disk_batch_together_and_each_equals_it_alone(model):
    # every policy in one batch: the probing ones' partial calls merge per branch and kind, the others'
    # evaluations with theirs; each rollout's decisions equal its run alone
    reqs = [
        request(5, "fixed", budget=3),
        request(6, "teacache", threshold=0.05),
        request(7, "first_block", threshold=0.08),
        request(8, "error_control", threshold=0.03),
        request(9, "magcache"),
        request(10, "teacache", threshold=0.2),
    ]
    cs, st = together_equal_each_alone(model, reqs)
    for c, r in zip(cs, reqs):
        for s in c.items:
            probes = s.probes("vision").tolist()
            assert probes == ([K] if r.disk.policy in ("teacache", "first_block") else [0]), r.disk.policy
    # the two teacache rollouts' probes merged: one call per diffusion step and rollout step for both
    assert st.calls["vision.probe"] == 2 * K and st.merged["vision.probe"] == 2 * 2 * K
    assert st.calls["vision.head"] == 2 * K and st.merged["vision.head"] == 2 * K


@pytest.mark.slow
def test_a_heavy_rollout_holds_a_small_ones_calls_a_bounded_number_of_rounds():
    """Issue 29: a 2-step K = 4 rollout beside a batch-16 K = 1000 ``none`` rollout waited for all
    1000 of the big one's TrajDiT calls before its own VisDiT call ran. Each call now waits at most
    MAX_WAIT_ROUNDS rounds, so the small one ends within a few hundred of the big one's calls."""
    from disk.orchestration.batching import MAX_WAIT_ROUNDS

    analytic = load_world_model("analytic").model
    svc, batcher = batched_service(analytic)
    big = RolloutRequest(steps=1, seed=2, batch=16, disk=DiskConfig(policy="none", diffusion_steps=1000))
    small = RolloutRequest(steps=2, seed=1, disk=DiskConfig(diffusion_steps=4, warmup=2))
    try:
        c_big = add(batcher, svc, big)
        while batcher.stats.calls["trajectory"] < 10:  # the big one is into its TrajDiT phase
            time.sleep(0.001)
        at_start = batcher.stats.calls["trajectory"]
        c_small = add(batcher, svc, small)
        wait_all([c_small])
        big_calls = batcher.stats.calls["trajectory"] - at_start  # TrajDiT calls meanwhile (merged or not)
        wait_all([c_big])
    finally:
        batcher.shutdown()
    assert c_small.end == c_big.end == [("end", None)]
    # per rollout step of the small one: MST, <= 4 TrajDiT, <= 4 VisDiT, decode, each waiting
    # MAX_WAIT_ROUNDS rounds at most
    assert big_calls <= 2 * 10 * (MAX_WAIT_ROUNDS + 1), big_calls
    assert big_calls < 900  # before: it waited for all of them (about 990)


def test_max_batch_bounds_a_merged_call_and_the_observer_sees_each_call():
    """``max_batch`` splits the waiting calls of one network into calls of at most that many samples
    (in order; one larger call runs alone); ``observe`` gets (kind, samples, seconds) of every call;
    ``once`` runs one awaitable as a rollout of one result."""
    from disk.orchestration.batching import once

    class Echo:
        async def trajectory(self, x, t, cond):
            return x * 2

    seen: list = []
    threads: list = []
    batcher = Batcher(max_batch=4, threads=lambda: threads.append(1) or 1, observe=lambda k, n, s: seen.append((k, n)))
    nets = BatchingNetworks(Echo())
    results: dict = {}
    done = threading.Event()
    sizes = [2, 2, 3, 5, 1]
    gate = threading.Barrier(2)

    def emit_for(i):
        def emit(kind, value):
            results.setdefault(i, []).append((kind, value))
            if sum(1 for v in results.values() for k, _ in v if k == "end") == len(sizes):
                done.set()

        return emit

    # hold the engine thread in a job, so that every call waits for the same round
    batcher.submit(gate.wait)
    for i, n in enumerate(sizes):
        x = torch.full((n, 1), float(i))
        batcher.add(once(nets.trajectory(x, torch.zeros(n), {})), emit_for(i))
    gate.wait()
    assert done.wait(30)
    batcher.shutdown()
    for i, n in enumerate(sizes):
        (kind, value), end = results[i]
        assert kind == "item" and end == ("end", None)
        assert torch.equal(value, torch.full((n, 1), 2.0 * i))
    # in order, at most 4 samples a call: [2, 2], [3], [5] (alone, larger than the bound), [1]
    assert seen == [("trajectory", 4), ("trajectory", 3), ("trajectory", 5), ("trajectory", 1)]
    assert threads  # asked before the calls
    with pytest.raises(ValueError, match="max_batch: must be >= 1"):
        Batcher(max_batch=0)
