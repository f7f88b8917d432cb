"""Closed-loop driving scores of a driven ego path in a :class:`~disk.world.Scene`, in the
spirit of NAVSIM's PDM score (PDMS).

The path: poses ``[T, 3]`` (x, y, yaw [deg]) relative to the start frame ``start_index``, one per
time step (``path[k]`` is at step ``start_index + k + 1``, as :func:`integrate_deltas` of predicted
delta poses gives them, cf. :meth:`Scene.future_poses`). The ego box is 4.5 m x 1.9 m centred on
the pose.

Sub-scores:

- ``no_collision``: 1 if the ego box never overlaps a vehicle box at the same time step, else 0.
- ``drivable_area``: the fraction of steps with the ego box centre and its four corners on the
  road (``|lateral offset from the reference line| <= road half width``); ``drivable_area_ok`` is
  1 if that fraction is 1, else 0.
- ``progress``: driven arc length along the road over the ground-truth ego's over the same time,
  clipped to [0, 1] (1 where the ground truth moves under 0.5 m).
- ``comfort``: 1 if the longitudinal acceleration stays in [-4.05, 2.40] m/s^2, the longitudinal
  jerk within +-4.13 m/s^3 and the lateral acceleration within +-4.89 m/s^2 (NAVSIM's bounds),
  from finite differences over the path preceded by the ground-truth poses of the 3 steps up to
  the start (so a jump away from the current motion counts), else 0.
- ``ttc``: 1 if at every step the time to collision with every vehicle ahead in the ego's corridor
  (lateral overlap of the boxes, constant velocities) is at least ``TTC_MIN = 1.0`` s, else 0.

``pdms = no_collision * drivable_area_ok * (5 * progress + 2 * comfort + 5 * ttc) / 12``.
"""

from __future__ import annotations

import numpy as np

from disk_client.geometry import box_corners, boxes_overlap, compose, relative

__all__ = ["score_path", "EGO_LENGTH", "EGO_WIDTH", "COMFORT_LIMITS", "TTC_MIN"]

EGO_LENGTH, EGO_WIDTH = 4.5, 1.9
COMFORT_LIMITS = {"lon_acc_min": -4.05, "lon_acc_max": 2.40, "lon_jerk": 4.13, "lat_acc": 4.89}
TTC_MIN = 1.0


def _ego_boxes(world: np.ndarray) -> np.ndarray:
    n = len(world)
    return np.concatenate((world, np.full((n, 1), EGO_LENGTH), np.full((n, 1), EGO_WIDTH)), axis=1)


def _collided(scene, ego: np.ndarray, vehicles: list[np.ndarray]) -> bool:
    """Whether an ego box overlaps a vehicle box at the same time step."""
    if len(scene.traffic):
        for k in range(len(ego)):
            if np.any(boxes_overlap(ego[k][None], vehicles[k][:, :5])):
                return True
    return False


def _drivable_area(road, world: np.ndarray, ego: np.ndarray, gt_s: np.ndarray) -> tuple[float, np.ndarray]:
    """The fraction of steps with the centre and the corners of the ego box on the road, and the
    arc lengths of those points along it (``[T, 5]``)."""
    pts = np.concatenate((world[:, None, :2], box_corners(ego)), axis=1)  # [T, 5, 2]
    guess = np.broadcast_to(gt_s[:, None], pts.shape[:2])
    s_pts, lat, _ = road.project(pts[..., 0], pts[..., 1], s_guess=guess, iterations=4)
    on_road = np.all(np.abs(lat) <= road.half_width + 1e-9, axis=1)
    return float(on_road.mean()), s_pts


def _progress(traj, start_index: int, s_pts: np.ndarray, gt_s: np.ndarray) -> float:
    """Driven arc length along the road over the ground truth's, clipped to [0, 1]."""
    s0 = float(traj.arc_length(start_index))
    driven = float(s_pts[-1, 0]) - s0
    expected = float(gt_s[-1]) - s0
    return 1.0 if expected < 0.5 else float(np.clip(driven / expected, 0.0, 1.0))


def _comfort(traj, start_index: int, world: np.ndarray, dt: float) -> float:
    """1 if the accelerations and the jerk stay in NAVSIM's bounds, else 0: finite differences over
    history (3 ground-truth steps) + path."""
    hist_idx = np.arange(max(start_index - 3, traj.first_index), start_index + 1)
    full = np.concatenate((traj.pose(hist_idx), world), axis=0)
    xy = full[:, :2]
    if len(full) < 4:
        return 1.0
    vel = np.diff(xy, axis=0) / dt  # [n-1] at midpoints
    acc = np.diff(vel, axis=0) / dt  # [n-2] at the inner points
    yaw = np.deg2rad(full[1:-1, 2])
    tang = np.stack((np.cos(yaw), np.sin(yaw)), -1)
    norm = np.stack((-np.sin(yaw), np.cos(yaw)), -1)
    a_lon = (acc * tang).sum(-1)
    a_lat = (acc * norm).sum(-1)
    jerk = np.diff(a_lon) / dt
    lim = COMFORT_LIMITS
    ok = (
        a_lon.min() >= lim["lon_acc_min"]
        and a_lon.max() <= lim["lon_acc_max"]
        and np.abs(a_lat).max() <= lim["lat_acc"]
        and (jerk.size == 0 or np.abs(jerk).max() <= lim["lon_jerk"])
    )
    return 1.0 if ok else 0.0


def _ttc_ok(scene, start_index: int, world: np.ndarray, steps: np.ndarray, vehicles: list[np.ndarray]) -> float:
    """1 if the time to collision with every vehicle ahead in the ego's corridor stays at least
    ``TTC_MIN``, else 0."""
    if not len(scene.traffic):
        return 1.0
    dt = 1.0 / scene.fps
    prev_world = np.concatenate((scene.trajectory.pose(np.array([start_index])), world[:-1]), axis=0)
    for k in range(len(world)):
        veh = vehicles[k]
        prev_veh = scene.vehicle_states(int(steps[k]) - 1)
        local = relative(world[k], veh[:, :3])
        v_ego = (world[k, :2] - prev_world[k, :2]) / dt
        v_veh = (veh[:, :2] - prev_veh[:, :2]) / dt
        th = np.deg2rad(world[k, 2])
        closing = (v_ego - v_veh) @ np.array([np.cos(th), np.sin(th)])
        gap = local[:, 0] - 0.5 * (EGO_LENGTH + veh[:, 3])
        corridor = np.abs(local[:, 1]) < 0.5 * (EGO_WIDTH + veh[:, 4])
        ahead = corridor & (local[:, 0] > 0)
        ttc = np.where(gap <= 0, 0.0, np.where(closing > 1e-6, gap / np.maximum(closing, 1e-6), np.inf))
        if np.any(ahead & (ttc < TTC_MIN)):
            return 0.0
    return 1.0


def score_path(scene, start_index: int, path: np.ndarray) -> dict[str, float]:
    """Scores of ``path`` (see the module docstring) driven from frame ``start_index`` of
    ``scene``; returns a dict with ``no_collision, drivable_area, drivable_area_ok, progress,
    comfort, ttc, pdms`` (floats)."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    T = len(path)
    if T < 1:
        raise ValueError("the path needs at least one pose")
    scene._check(start_index, T + 1, "scored steps")
    dt = 1.0 / scene.fps
    traj = scene.trajectory
    world = compose(traj.pose(start_index), path)  # [T, 3]
    steps = np.arange(start_index + 1, start_index + T + 1)
    gt_s = traj.arc_length(steps)
    ego = _ego_boxes(world)
    vehicles = [scene.vehicle_states(int(i)) for i in steps]

    no_collision = 0.0 if _collided(scene, ego, vehicles) else 1.0
    drivable, s_pts = _drivable_area(scene.road, world, ego, gt_s)
    progress = _progress(traj, start_index, s_pts, gt_s)
    comfort = _comfort(traj, start_index, world, dt)
    ttc_ok = _ttc_ok(scene, start_index, world, steps, vehicles)
    dac_ok = 1.0 if drivable >= 1.0 - 1e-9 else 0.0
    pdms = no_collision * dac_ok * (5 * progress + 2 * comfort + 5 * ttc_ok) / 12.0
    return {
        "no_collision": no_collision,
        "drivable_area": drivable,
        "drivable_area_ok": dac_ok,
        "progress": progress,
        "comfort": comfort,
        "ttc": ttc_ok,
        "pdms": float(pdms),
    }
