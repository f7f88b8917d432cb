"""Served rollouts against the embedded engine, for test_triton.py and test_triton_deployments.py
(tests/triton_serving): a tritonserver started for one model, the embedded engine's rollout of the
same scene, the two compared, and the branch models' COND cache counters."""

import numpy as np
import torch

from disk.models import load_world_model
from disk.orchestration import RolloutEngine
from disk.triton.launcher import TritonServer
from disk.world import scene_contexts
from prom import metric


def start(model, tmp_path_factory, sampling="per_branch"):
    log = tmp_path_factory.mktemp("triton") / f"{model}-{sampling}.log"
    env = {"DISK_MODEL": model, "DISK_TRITON_SAMPLING": sampling}
    return TritonServer.on_free_ports(log_file=log, env=env).start(timeout=180)


def embedded(model_name, seed, batch, steps, config):
    model = load_world_model(model_name).model
    seeds = [seed + b for b in range(batch)]
    frames, poses = scene_contexts(seeds, model.codec.image_size, model.context_frames)
    engine = RolloutEngine(model)
    state = engine.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds)
    return engine.run(state, config, steps)


def assert_same(remote, local, atol):
    assert len(remote) == len(local)
    for r, e in zip(remote, local):
        assert r.step == e.step
        for b in ("trajectory", "vision"):
            want = ["".join("C" if m else "S" for m in col) for col in e.records[b].decisions.T.tolist()]
            assert r.event.decisions[b] == want
        assert np.abs(r.trajectory - e.trajectory.numpy()).max() <= atol
        diff = np.abs(r.frames.astype(int) - e.frames.numpy().astype(int))
        assert diff.max() <= (0 if atol == 0 else 1)


def cond_cache(text, model):
    return {o: metric(text, "disk_cond_cache_total", model=model, outcome=o) for o in ("hit", "miss", "store")}
