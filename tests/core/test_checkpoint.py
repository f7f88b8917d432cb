"""The trained tiny checkpoint shipped in the package: it loads, and its closed-loop rollouts keep
the road on screen (the predicted frames are closer to their own scene than to another scene)."""

import json

import numpy as np
import pytest
import torch

from disk.models import load_world_model
from disk.models.registry import packaged_checkpoint
from disk.orchestration import RolloutEngine
from disk.world import make_scenes, split_seeds, stacked_context
from disk_client.protocol import DiskConfig

CKPT = packaged_checkpoint("tiny")
pytestmark = pytest.mark.skipif(CKPT is None, reason="no trained tiny checkpoint in disk/weights/")


def test_packaged_checkpoint_loads_with_its_training_record():
    loaded = load_world_model("tiny")
    assert not loaded.random_weights and loaded.source.startswith("packaged:")
    assert CKPT.stat().st_size <= 25 * 2**20
    record = json.loads(CKPT.with_suffix(".train.json").read_text())
    assert record["steps_done"] > 0


@pytest.mark.slow
def test_closed_loop_rollout_keeps_the_road_on_screen():
    model = load_world_model("tiny").model
    engine = RolloutEngine(model)
    seeds = split_seeds("val", 3, offset=50)
    scenes = make_scenes(seeds)
    frames_np, poses_np = stacked_context(scenes, 9, 10)
    frames, poses = torch.from_numpy(frames_np), torch.from_numpy(poses_np)
    state = engine.start(frames, poses, seeds)
    steps = 6
    results = engine.run(state, DiskConfig(), steps)
    pred = np.stack([r.frames.numpy() for r in results], axis=1).astype(np.float64)  # [B, S, H, W, 3]
    real = np.stack([sc.frames(10, steps) for sc in scenes]).astype(np.float64)
    for b in range(len(scenes)):
        own = np.mean((pred[b] - real[b]) ** 2)
        others = [np.mean((pred[b] - real[o]) ** 2) for o in range(len(scenes)) if o != b]
        assert own < min(others), (b, own, others)
    # the ego keeps driving forward, at a plausible typical speed (5 Hz steps: 0.5 .. 4 m a step is
    # 2.5 .. 20 m/s); single steps of the short-trained model can be far off (up to ~8 m seen)
    motion = np.stack([r.trajectory[:, 0].numpy() for r in results])
    assert np.all(motion[..., 0] > 0.2)
    assert 0.5 < float(np.median(motion[..., 0])) < 4.0
