"""Closed-loop driving scores (a PDMS-like score) on the procedural world."""

import numpy as np
import pytest

from disk.world import Scene
from disk.world.scoring import score_path
from disk_client.geometry import relative


@pytest.fixture(scope="module")
def scene():
    return Scene.from_scenario("traffic", 1, num_frames=200)


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_ground_truth_scores_perfectly(seed):
    sc = Scene.from_scenario("traffic", seed, num_frames=200)
    for start in (10, 60, 120):
        r = score_path(sc, start, sc.future_poses(start, 15))
        assert r["no_collision"] == 1 and r["drivable_area"] == 1 and r["comfort"] == 1
        assert r["progress"] > 0.99 and r["pdms"] > 0.99


def test_off_road_path(scene):
    gt = scene.future_poses(20, 15).astype(np.float64)
    off = gt.copy()
    off[:, 1] -= np.linspace(0.5, 8.0, 15)  # drift to the right, off the road
    r = score_path(scene, 20, off)
    assert r["drivable_area"] < 1 and r["drivable_area_ok"] == 0 and r["pdms"] == 0


def test_driving_into_a_vehicle(scene):
    start = 20
    base = scene.trajectory.pose(start)
    j = int(np.argmin(np.abs(scene.vehicles(start)[:, 0] - 20.0)))
    path = np.stack([relative(base, scene.vehicle_states(start + k)[j, :3]) for k in range(1, 16)])
    r = score_path(scene, start, path)
    assert r["no_collision"] == 0 and r["pdms"] == 0


def test_standing_still(scene):
    r = score_path(scene, 20, np.zeros((15, 3)))
    assert r["progress"] < 0.01 and r["comfort"] == 0
