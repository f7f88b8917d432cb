"""The procedural driving world: determinism, shapes, pose consistency and visible motion."""

import numpy as np
import pytest

from disk.viz import render_scene
from disk_client.geometry import compose, deltas_from_relative, integrate_deltas, inverse, relative
from disk.world import (
    PALETTES,
    SCENARIOS,
    SPLITS,
    Camera,
    Scene,
    split_of,
    split_seeds,
)


@pytest.fixture(scope="module")
def straight():
    return Scene.from_scenario("straight", 3, lane_change_prob=0.0, vehicles=(0, 0))


# -- geometry -------------------------------------------------------------------------------------
def test_compose_relative_inverse_roundtrip():
    rng = np.random.default_rng(0)
    a = rng.uniform([-50, -50, -180], [50, 50, 180], (20, 3))
    b = rng.uniform([-50, -50, -180], [50, 50, 180], (20, 3))
    np.testing.assert_allclose(compose(a, relative(a, b))[:, :2], b[:, :2], atol=1e-9)
    yaw_err = (compose(a, relative(a, b))[:, 2] - b[:, 2] + 180) % 360 - 180
    np.testing.assert_allclose(yaw_err, 0, atol=1e-9)
    np.testing.assert_allclose(compose(a, inverse(a)), 0, atol=1e-9)


def test_compose_convention():
    # 10 m forward after turning 90 deg left ends up 10 m to the left
    p = compose(np.array([0.0, 0.0, 90.0]), np.array([10.0, 0.0, 0.0]))
    np.testing.assert_allclose(p, [0.0, 10.0, 90.0], atol=1e-9)


def test_integrate_and_deltas_are_inverse():
    rng = np.random.default_rng(1)
    deltas = np.stack((rng.uniform(0, 3, 15), rng.normal(0, 0.1, 15), rng.normal(0, 2, 15)), -1).astype(np.float32)
    poses = integrate_deltas(deltas)
    assert poses.dtype == np.float32 and poses.shape == (15, 3)
    np.testing.assert_allclose(deltas_from_relative(poses), deltas, atol=1e-4)
    np.testing.assert_allclose(poses[0], deltas[0], atol=1e-6)
    # batched
    batch = np.stack((deltas, deltas[::-1]))
    np.testing.assert_allclose(integrate_deltas(batch)[1], integrate_deltas(deltas[::-1]), atol=1e-5)


def test_geometry_accepts_torch():
    torch = pytest.importorskip("torch")
    d = torch.tensor([[1.0, 0.0, 10.0], [1.0, 0.0, 10.0]])
    p = integrate_deltas(d)
    assert isinstance(p, torch.Tensor) and p.dtype == torch.float32
    assert torch.allclose(deltas_from_relative(p), d, atol=1e-5)


# -- determinism and shapes -----------------------------------------------------------------------
def test_same_seed_same_frames_different_seed_different():
    a = Scene(7).frames(0, 4)
    b = Scene(7).frames(0, 4)
    c = Scene(8).frames(0, 4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(Scene(7).delta_poses(0, 30), Scene(7).delta_poses(0, 30))
    assert np.array_equal(
        Scene.from_scenario("s_curve", 2).frames(5, 2), Scene.from_scenario("s_curve", 2).frames(5, 2)
    )


def test_frame_shapes_and_dtypes(straight):
    f = straight.frames(3, 4)
    assert f.shape == (4, 64, 128, 3) and f.dtype == np.uint8
    assert f.std() > 10  # not a blank image
    frames, deltas = straight.context()
    assert frames.shape == (10, 64, 128, 3) and frames.dtype == np.uint8
    assert deltas.shape == (10, 3) and deltas.dtype == np.float32
    assert np.array_equal(frames, straight.frames(0, 10))
    assert np.array_equal(deltas, straight.delta_poses(0, 10))
    fut = straight.future_poses(9)
    assert fut.shape == (15, 3) and fut.dtype == np.float32
    small = Scene(1, image_size=(32, 48))
    assert small.frames(0, 2).shape == (2, 32, 48, 3)


def test_index_errors(straight):
    n = straight.num_frames
    with pytest.raises(IndexError):
        straight.frames(n - 1, 2)
    with pytest.raises(IndexError):
        straight.future_poses(n - 10)
    with pytest.raises(IndexError):
        straight.context(index=5)


def test_scenarios():
    assert {"straight", "left_curve", "right_curve", "s_curve", "braking"} <= set(SCENARIOS)
    with pytest.raises(ValueError, match="straight"):
        Scene.from_scenario("nope", 0)
    with pytest.raises(ValueError):
        Scene.from_scenario("straight", 0, not_a_parameter=1)
    assert Scene.from_scenario("straight", 0, num_frames=50).num_frames == 50


# -- poses ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["random", "left_curve", "s_curve", "braking"])
def test_future_poses_match_integrated_deltas(name):
    scene = Scene.from_scenario(name, 5)
    for i in (0, 9, 37, 120):
        fut = scene.future_poses(i)
        np.testing.assert_allclose(integrate_deltas(scene.delta_poses(i + 1, 15)), fut, atol=1e-4)
        np.testing.assert_allclose(deltas_from_relative(fut), scene.delta_poses(i + 1, 15), atol=1e-4)


def test_forward_motion_is_positive_x(straight):
    d = straight.delta_poses(0, 100)
    assert np.all(d[:, 0] > 0.5)
    assert np.all(np.abs(d[:, 1:]) < 1e-6)  # straight road: no lateral motion, no yaw
    fut = straight.future_poses(20)
    assert np.all(np.diff(fut[:, 0]) > 0)
    assert np.allclose(d[:, 0], [straight.speed(i) / straight.fps for i in range(100)], rtol=0.1)


def test_braking_slows_to_a_stop():
    scene = Scene.from_scenario("braking", 1)
    d = scene.delta_poses(0, 120)[:, 0]
    assert np.all(d >= -1e-6) and d[0] > 2.0 and d[-1] < 1e-3
    assert np.all(np.diff(d) <= 1e-5)
    assert np.array_equal(scene.render(118), scene.render(119))  # standing still: the view holds


def test_curves_turn_the_right_way():
    left = Scene.from_scenario("left_curve", 4, lane_change_prob=0.0).delta_poses(15, 30)
    right = Scene.from_scenario("right_curve", 4, lane_change_prob=0.0).delta_poses(15, 30)
    assert np.all(left[:, 2] > 0.05) and np.all(left[:, 0] > 0)
    assert np.all(right[:, 2] < -0.05)
    s = Scene.from_scenario("s_curve", 4, lane_change_prob=0.0).delta_poses(0, 120)[:, 2]
    assert s.max() > 0.2 and s.min() < -0.2
    assert np.argmax(s) < np.argmin(s)  # left first, then right


# -- the camera and the view ----------------------------------------------------------------------
def test_camera_projection_roundtrip():
    cam = Camera()
    u = np.array([0.0, 30.0, 64.0, 127.0])
    v = np.array([63.0, 40.0, 30.0, 27.0])
    g = cam.ground(u, v)
    uv, depth = cam.project(np.concatenate((g, np.zeros((4, 1))), axis=1))
    np.testing.assert_allclose(uv, np.stack((u, v), -1), atol=1e-9)
    assert np.all(depth > 0)
    assert 20 < cam.horizon_row < 32  # the horizon sits a bit above the image centre
    assert cam.intrinsics.shape == (3, 3) and cam.extrinsics.shape == (4, 4)


def _luma(frame):
    return frame.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _bilinear(img, u, v):
    h, w = img.shape
    u = np.clip(u, 0, w - 1.001)
    v = np.clip(v, 0, h - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    top = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    bot = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bot * fv


def _marking_profile(scene, frame, xs):
    """Image brightness sampled along the dashed centre line, as a function of its forward
    distance ``xs`` [m] from the ego (the line runs at the ego's lateral offset from it)."""
    lat = -scene.road.lane_center(scene.config.ego_lane)
    uv, _ = scene.camera.project(np.stack((xs, np.full_like(xs, lat), np.zeros_like(xs)), -1))
    return _bilinear(_luma(frame), uv[:, 0], uv[:, 1])


def test_road_moves_toward_the_ego(straight):
    """The dashes of the centre line come closer by the distance the ego drove.

    Along the dashed line, the brightness profile of frame t+1 over forward distance x matches
    that of frame t at x + shift; the best-correlated shift (searched in [-4, 4] m, under half the
    9 m dash period) is positive, i.e. the dashes moved toward the camera (down the image), and
    equals the ego's forward motion of that step."""
    xs = np.arange(5.0, 25.0, 0.05)
    shifts = np.arange(-4.0, 4.0001, 0.05)
    for t in (3, 10, 17, 25, 33):
        f0, f1 = straight.frames(t, 2)
        b1 = _marking_profile(straight, f1, xs)
        b1 = b1 - b1.mean()
        scores = []
        for sh in shifts:
            b0 = _marking_profile(straight, f0, xs + sh)
            b0 = b0 - b0.mean()
            scores.append(b0 @ b1 / (np.linalg.norm(b0) * np.linalg.norm(b1) + 1e-9))
        best = shifts[int(np.argmax(scores))]
        dx = float(straight.delta_poses(t + 1, 1)[0, 0])
        assert max(scores) > 0.8
        assert best > 0.5
        assert abs(best - dx) < 0.5, (t, best, dx)


def test_render_scene_writes_pngs_and_gif(tmp_path):
    out = render_scene(2, tmp_path / "scene", frames=4, scenario="left_curve")
    assert len(out.pngs) == 4 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in out.pngs)
    assert out.pngs[0].name == "frame_000.png"
    assert out.gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_closed_loop_helpers():
    scene = Scene.from_scenario("left_curve", 2)
    pose = scene.trajectory.pose(30)
    s, lateral, heading_err = scene.road_coordinates(pose)
    assert abs(s - scene.trajectory.arc_length(30)) < 0.05
    assert abs(lateral) < 1e-3 and abs(heading_err) < 1e-3
    _, lateral2, err2 = scene.road_coordinates(pose + np.array([0.0, 0.0, 5.0]))
    assert abs(err2 - 5.0) < 1e-3
    view = scene.render_pose(pose, index=30)
    assert view.shape == (64, 128, 3)
    assert np.abs(view.astype(int) - scene.render(30)).max() <= 2


# -- traffic, lane changes, lighting, splits ------------------------------------------------------
def test_vehicles_are_rendered_where_projected():
    scene = Scene.from_scenario("traffic", 1)
    assert len(scene.traffic) >= 1
    found = 0
    for i in (0, 40, 80):
        veh = scene.vehicles(i)
        assert veh.shape == (len(scene.traffic), 5)
        world = scene.vehicle_states(i)
        assert world.shape == (len(scene.traffic), 6)
        full, empty = scene.render(i).astype(int), scene.render(i, traffic=False).astype(int)
        for x, y, _, length, _ in veh:
            if not 8.0 < x < 60.0:
                continue
            # the middle of the rear face, half way up
            uv, depth = scene.camera.project(np.array([x - 0.5 * length, y, 0.7]))
            u, v = int(round(uv[0])), int(round(uv[1]))
            if 0 <= u < 128 and 0 <= v < 64 and depth > 0:
                assert np.abs(full[v, u] - empty[v, u]).sum() > 15, (i, x, y)
                found += 1
    assert found >= 1


def test_ground_truth_never_hits_vehicles():
    from disk_client.geometry import boxes_overlap

    for seed in range(6):
        scene = Scene.from_scenario("traffic", seed, num_frames=200)
        for i in range(0, 200, 5):
            ego = np.array([[0.0, 0.0, 0.0, 4.5, 1.9]])
            assert not np.any(boxes_overlap(ego, scene.vehicles(i)))


def test_lane_change_follows_the_poses():
    scene = Scene.from_scenario("lane_change", 2, layout="straight", vehicles=(0, 0))
    lc = scene.lane_changes[0]
    i0, i1 = int(lc.start * scene.fps) - 1, int((lc.start + lc.duration) * scene.fps) + 2
    change = scene.lateral_offset(i1) - scene.lateral_offset(i0)
    assert abs(abs(change) - scene.road.lane_width) < 0.05
    fut = scene.future_poses(i0, i1 - i0)
    np.testing.assert_allclose(integrate_deltas(scene.delta_poses(i0 + 1, i1 - i0)), fut, atol=1e-3)
    assert abs(abs(fut[-1, 1]) - scene.road.lane_width) < 0.05  # straight road: y is the offset
    d = scene.delta_poses(i0 + 1, i1 - i0)
    # the yaw follows the path: each step moves along the previous heading's direction
    assert np.all(np.abs(d[:, 1]) < 0.05) and np.abs(d[:, 2]).max() > 0.5


def test_palettes_differ_across_seeds():
    names = {Scene(seed).palette.name for seed in range(30)}
    assert len(names) >= 3 and names <= set(PALETTES)
    skies = {tuple(np.round(Scene(seed).palette.sky_zenith, 3)) for seed in range(6)}
    assert len(skies) > 1
    assert Scene(5, config=Scene(0).config.with_overrides(lighting="dusk")).palette.name == "dusk"


def test_splits():
    assert SPLITS == {"train": (0, 1_000_000), "val": (1_000_000, 2_000_000)}
    assert split_seeds("train", 3) == [0, 1, 2]
    assert split_seeds("val", 2, offset=5) == [1_000_005, 1_000_006]
    assert split_of(7) == "train" and split_of(1_500_000) == "val"
    with pytest.raises(ValueError):
        split_of(2_000_000)
    with pytest.raises(ValueError):
        split_seeds("val", 10, offset=999_995)


# -- pinned output --------------------------------------------------------------------------------
# sha256 of a few scenes' frames, poses and traffic, computed before the world was split into modules:
# the scenes (and with them the training data and the evaluation) must stay bit-for-bit the same.
# A change of numpy's build may move a last bit of the float math; then re-pin on purpose, not casually.
# The float math also depends on the CPU numpy runs on: with AVX512_SKX numpy (1.26) evaluates its
# float64 transcendental functions with its own SIMD kernels, elsewhere with the C library, and some
# scenes come out a last bit apart (first seen on an AVX2 host, 2026-12-22). So each scene is pinned
# for both paths (``None`` where both give the same bytes).
PINNED = [
    (None, 0, "fb9701ed1c290f1816d6e9bd93495c6c19a71e4e776a770fe6de54a7a557efff",
     "4a0da1cf237f4d7783ba59c66408ac73136033c3079f4d9a04d00e0c8e943f9a"),
    (None, 1000001, "9c37ffc2127a1471a2c3f148554bd97641162aa4d844f6b5a4eed70a91c2dbc5", None),
    ("traffic", 3, "214f608965dbddb07a1ed3549a69350a7f0704d5aa43ddfbfe1183cd4db63518", None),
    ("lane_change", 2, "fa6e07fc78a8667416eee762ee2568232700ab68929b351bbd205533f76c6e19",
     "cd94d5523146cda9802accb6b67463a9b32e6c21cc9c9cb07a8f03c7215d12f8"),
    ("braking", 1, "894002fdb459367a4e42d75ab56ed839137f52d1acbd81a8b59f76a8b9ceb787",
     "c1878ae2f4b34c74449d6380406fe895ba73ffd35049a53952fedeb11e7324ea"),
    ("s_curve", 4, "a5ddc430efc3064d8ec503cef2f6be209b4bd4f8c530ec8a51510ce35d9fb404", None),
]


def numpy_simd_math() -> bool:
    """Whether numpy evaluates float64 transcendental functions with its AVX512_SKX kernels here."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features  # numpy 2
    except ImportError:
        from numpy.core._multiarray_umath import __cpu_features__ as features  # numpy 1
    return bool(features.get("AVX512_SKX"))


@pytest.mark.parametrize("scenario,seed,with_avx512,without", PINNED)
def test_scenes_are_pinned(scenario, seed, with_avx512, without):
    import hashlib

    scene = Scene(seed) if scenario is None else Scene.from_scenario(scenario, seed, num_frames=120)
    h = hashlib.sha256()
    h.update(scene.frames(0, 6).tobytes())
    h.update(scene.world_poses(0, scene.num_frames).tobytes())
    h.update(scene.delta_poses(1, 40).tobytes())
    h.update(scene.vehicle_states(6).tobytes())
    expected = with_avx512 if numpy_simd_math() or without is None else without
    assert h.hexdigest() == expected, f"numpy's AVX512_SKX math: {numpy_simd_math()}"
