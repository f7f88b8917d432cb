"""Scenario contexts rendered in a child process (disk.world.worker): the same frames as in process,
the world's errors as the service's, and a child that dies or cannot start costs no request; a pool
of children renders requests that arrive together side by side."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from disk.gateway.backends import EmbeddedBackend
from disk.models import load_world_model
from disk.service import InvalidRequest, RolloutService
from disk.settings import Settings
from disk.world import scene_contexts
from disk.world.worker import RenderPool, RenderTimeout, RenderWorker
from disk_client.protocol import RolloutRequest

SIZE = (64, 128)


@pytest.fixture
def worker():
    w = RenderWorker()
    yield w
    w.close()


def test_the_child_renders_what_the_process_renders(worker):
    for seeds, scenario in (([1_000_001, 1_000_002], None), ([7], "left_curve"), ([3], "braking")):
        frames, poses = worker.render(seeds, SIZE, 10, scenario)
        want_frames, want_poses = scene_contexts(seeds, SIZE, 10, scenario)
        assert frames.dtype == want_frames.dtype and poses.dtype == want_poses.dtype
        assert np.array_equal(frames, want_frames) and np.array_equal(poses, want_poses)
    assert worker._proc is not None and worker._proc.poll() is None  # rendered there, and still up


def test_an_unknown_scenario_is_the_worlds_error(worker):
    with pytest.raises(ValueError, match="unknown scenario 'moon'; valid scenarios: .*left_curve"):
        worker.render([1], SIZE, 10, "moon")
    frames, _ = worker.render([1], SIZE, 10, None)  # and the child goes on serving
    assert frames.shape == (1, 10, *SIZE, 3)


def test_a_child_that_died_is_started_again(worker):
    first, _ = worker.render([5], SIZE, 10, None)
    pid = worker._proc.pid
    worker._proc.kill()
    worker._proc.wait()
    again, _ = worker.render([5], SIZE, 10, None)
    assert worker._proc.pid != pid
    assert np.array_equal(first, again)


def test_a_child_that_cannot_start_renders_in_process(worker, monkeypatch, caplog):
    def broken():
        raise OSError("no such interpreter")

    monkeypatch.setattr(worker, "_start", broken)
    with caplog.at_level(logging.WARNING):
        frames, poses = worker.render([9], SIZE, 10, None)
    want_frames, want_poses = scene_contexts([9], SIZE, 10, None)
    assert np.array_equal(frames, want_frames) and np.array_equal(poses, want_poses)
    assert sum("render worker failed" in r.getMessage() for r in caplog.records) == 2  # tried twice


def test_the_service_renders_through_its_worker(worker):
    model = load_world_model("analytic").model
    plain = RolloutService(model, settings=Settings(model="analytic", render_process=False))
    served = RolloutService(model, settings=Settings(model="analytic"))
    served.render_worker = worker
    req = RolloutRequest(steps=1, seed=4, batch=2, scenario="right_curve")
    got = asyncio.run(served.acontext(req))
    want = plain.context(req)
    assert all(np.array_equal(g.numpy(), w.numpy()) for g, w in zip(got, want))
    with pytest.raises(InvalidRequest, match="^scenario: unknown scenario 'moon'"):
        served.context(RolloutRequest(steps=1, scenario="moon"))


def test_the_embedded_backend_renders_in_a_child_unless_told_not_to():
    model = load_world_model("analytic").model
    on = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic", render_workers=3)))
    serial = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic", render_workers=3, batching=False)))
    off = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic", render_process=False)))
    try:
        assert isinstance(on.service.render_worker, RenderPool) and on.service.render_worker.size == 3
        assert serial.service.render_worker.size == 1  # the serial engine renders one request at a time
        # the service renders on a thread per child
        assert [b.service._render_threads for b in (on, serial, off)] == [3, 1, 1]
        assert off.service.render_worker is None
    finally:
        for backend in (on, serial, off):
            asyncio.run(backend.close())


HANG = [sys.executable, "-c", "import time; time.sleep(600)"]  # a child that never answers


def test_a_child_that_hangs_costs_one_request_in_bounded_time():
    w = RenderWorker(timeout_s=1.0, command=HANG)
    try:
        t0 = time.monotonic()
        with pytest.raises(RenderTimeout, match=r"within 1 s \(render_timeout_s\), twice"):
            w.render([2], SIZE, 10, None)
        assert time.monotonic() - t0 < 10  # two children, a second each
        assert w._proc is None  # the second one killed too
        # the next request gets a fresh child (with the default time to answer: a cold start on a
        # loaded machine imports numpy and the world in more than a second)
        w.command, w.timeout_s = RenderWorker().command, RenderWorker().timeout_s
        frames, _ = w.render([2], SIZE, 10, None)
        assert np.array_equal(frames, scene_contexts([2], SIZE, 10, None)[0])
    finally:
        w.close()


@pytest.mark.slow
def test_a_stopped_child_is_replaced_within_the_request():
    w = RenderWorker(timeout_s=5.0)  # time for the replacement's cold start on a loaded machine
    try:
        w.render([3], SIZE, 10, None)
        stopped = w._proc
        os.kill(stopped.pid, signal.SIGSTOP)  # alive but answering nothing
        frames, poses = w.render([3], SIZE, 10, None)
        want_frames, want_poses = scene_contexts([3], SIZE, 10, None)
        assert np.array_equal(frames, want_frames) and np.array_equal(poses, want_poses)
        assert stopped.poll() is not None and w._proc.pid != stopped.pid  # killed, and replaced
    finally:
        w.close()


def test_the_embedded_backend_answers_a_hung_render_as_unavailable():
    from disk.gateway.backends import BackendUnavailable
    from disk.gateway.rollouts import refusal_of

    model = load_world_model("analytic").model
    backend = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic", render_timeout_s=0.5)))
    for w in backend.service.render_worker.workers:
        w.command = HANG

    async def first():
        async for event in backend.stream(RolloutRequest(steps=1), None, None, threading.Event()):
            return event

    try:
        with pytest.raises(BackendUnavailable, match="render_timeout_s") as e:
            asyncio.run(first())
        assert refusal_of(e.value, midway=False).status == 503
    finally:
        asyncio.run(backend.close())


def test_a_pool_renders_requests_that_arrive_together_side_by_side(tmp_path):
    """Each child waits for a file before it serves: the file is made only once both children are
    up, so the second request must have started its own child while the first was still in its."""
    go = tmp_path / "go"
    wait = [sys.executable, "-c", f"import os, time\nwhile not os.path.exists({str(go)!r}): time.sleep(0.01)\n"
            "from disk.world.worker import main\nmain()"]
    pool = RenderPool(2, timeout_s=30.0, command=wait)
    got = {}
    try:
        threads = [threading.Thread(target=lambda s=s: got.update({s: pool.render([s], SIZE, 10, None)})) for s in (5, 6)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while not all(w._proc is not None for w in pool.workers):
            assert time.monotonic() < deadline, "the second request did not get a child of its own"
            time.sleep(0.01)
        go.touch()
        for t in threads:
            t.join(30)
        for s in (5, 6):
            assert all(np.array_equal(g, w) for g, w in zip(got[s], scene_contexts([s], SIZE, 10, None)))
        assert len({w._proc.pid for w in pool.workers}) == 2
    finally:
        pool.close()
    with pytest.raises(ValueError, match="size: must be >= 1"):
        RenderPool(0)


def test_the_render_count_holds_while_any_render_runs():
    from disk.service import Rendering

    r = Rendering()
    assert not r.is_set()
    with r:
        with r:
            assert r.is_set()
        assert r.is_set()  # the first still runs
    assert not r.is_set()
