"""Scenario contexts rendered in a child process (disk.world.worker): the same frames as in process,
the world's errors as the service's, and a child that dies or cannot start costs no request."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

from disk.gateway.backends import EmbeddedBackend
from disk.models import load_world_model
from disk.schemas import RolloutRequest
from disk.service import InvalidRequest, RolloutService
from disk.settings import Settings
from disk.world import scene_contexts
from disk.world.worker import RenderWorker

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
    on = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic")))
    off = EmbeddedBackend(RolloutService(model, settings=Settings(model="analytic", render_process=False)))
    try:
        assert isinstance(on.service.render_worker, RenderWorker)
        assert off.service.render_worker is None
    finally:
        for backend in (on, off):
            asyncio.run(backend.close())
