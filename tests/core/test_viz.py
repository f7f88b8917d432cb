"""Output writers: PNG frames, MP4/GIF video, skip-pattern figures, trajectory plots, overlays."""

import sys
from pathlib import Path

import numpy as np
import pytest

from disk.world import Camera, Scene
from disk_client import viz
from disk_client.geometry import integrate_deltas

PNG = b"\x89PNG\r\n\x1a\n"
GIF = (b"GIF89a", b"GIF87a")


@pytest.fixture(scope="module")
def scene():
    return Scene.from_scenario("left_curve", 1)


@pytest.fixture(scope="module")
def frames(scene):
    return scene.frames(0, 6)


def _record(k, gate="trajectory_to_vision", all_compute=False, warmup=3, seed=0):
    rng = np.random.default_rng(seed)
    traj_safe = [i < warmup or bool(rng.random() < 0.1) for i in range(k)]
    vis_safe = [i < warmup for i in range(k)]
    traj = ["compute" if all_compute or s or rng.random() < 0.4 else "skip" for s in traj_safe]
    vis = [
        "compute" if all_compute or vs or (ts and gate != "none") or rng.random() < 0.3 else "skip"
        for ts, vs in zip(traj_safe, vis_safe)
    ]
    return {
        "step": 2,
        "gate": gate,
        "branches": {
            "trajectory": {"decisions": traj, "safety": traj_safe},
            "vision": {"decisions": vis, "safety": vis_safe},
        },
    }


def test_save_frames_png(tmp_path, frames):
    from PIL import Image

    paths = viz.save_frames_png(frames, tmp_path / "raw")
    assert [p.name for p in paths] == [f"frame_{i:03d}.png" for i in range(len(frames))]
    assert all(p.read_bytes()[:8] == PNG for p in paths)
    with Image.open(paths[2]) as im:
        assert np.array_equal(np.asarray(im), frames[2])  # raw, lossless
    big = viz.save_frames_png(frames[:2], tmp_path / "big", prefix="view", scale=3)
    assert big[0].name == "view_000.png"
    with Image.open(big[0]) as im:
        assert im.size == (128 * 3, 64 * 3)


def test_save_video_mp4(tmp_path, frames):
    pytest.importorskip("av")
    p = viz.save_video(frames, tmp_path / "roll.mp4", fps=5, scale=4)
    assert p.suffix == ".mp4" and p.stat().st_size > 0
    assert p.read_bytes()[4:8] == b"ftyp"
    import av

    with av.open(str(p)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (512, 256)
        assert sum(1 for _ in c.decode(video=0)) == len(frames)


def test_save_video_odd_size_mp4(tmp_path):
    pytest.importorskip("av")
    odd = np.random.default_rng(0).integers(0, 255, (3, 15, 21, 3), dtype=np.uint8)
    p = viz.save_video(odd, tmp_path / "odd", scale=1)
    assert p.suffix == ".mp4" and p.read_bytes()[4:8] == b"ftyp"


def test_save_video_gif_fallback(tmp_path, frames, monkeypatch):
    forced = viz.save_video(frames, tmp_path / "a.mp4", fmt="gif")
    assert forced.suffix == ".gif" and forced.read_bytes()[:6] in GIF
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` now raises ImportError
    p = viz.save_video(frames, tmp_path / "b.mp4", scale=2)
    assert p.suffix == ".gif" and p.read_bytes()[:6] in GIF
    from PIL import Image

    with Image.open(p) as im:
        assert im.n_frames == len(frames) and im.size == (256, 128)


@pytest.mark.parametrize(
    "k,gate,all_compute",
    [
        (10, "trajectory_to_vision", False),
        (100, "trajectory_to_vision", False),
        (100, "none", True),
        (10, "none", True),
    ],
)
def test_plot_skip_pattern(tmp_path, k, gate, all_compute):
    rec = _record(k, gate=gate, all_compute=all_compute)
    p = viz.plot_skip_pattern(rec, tmp_path / f"skip_{k}_{gate}.png")
    assert p.exists() and p.read_bytes()[:8] == PNG and p.stat().st_size > 1000


def test_plot_skip_pattern_options(tmp_path):
    rec = _record(20)
    rec["warmup"] = 5
    rec["branches"]["vision"]["decisions"] = [d == "compute" for d in rec["branches"]["vision"]["decisions"]]
    assert viz.plot_skip_pattern(rec, tmp_path / "w.png", title="custom").read_bytes()[:8] == PNG
    del rec["branches"]["vision"]["safety"]
    assert viz.plot_skip_pattern(rec, tmp_path / "nosafety.png", warmup=0).exists()
    bad = _record(10)
    bad["branches"]["vision"]["decisions"] = bad["branches"]["vision"]["decisions"][:5]
    with pytest.raises(ValueError):
        viz.plot_skip_pattern(bad, tmp_path / "bad.png")


def test_plot_trajectory(tmp_path, scene):
    deltas = scene.delta_poses(10, 40)
    pred = deltas + np.array([0.0, 0.02, 0.1], dtype=np.float32)
    p = viz.plot_trajectory(pred, tmp_path / "traj.png", ground_truth=scene.future_poses(9, 40))
    assert p.read_bytes()[:8] == PNG
    plans = np.stack([scene.future_poses(i) for i in range(9, 49)])
    p2 = viz.plot_trajectory(plans, tmp_path / "plans.png")
    assert p2.read_bytes()[:8] == PNG


def test_frame_with_trajectory(scene):
    frame = scene.render(20)
    out = viz.frame_with_trajectory(frame, scene.future_poses(20), scale=4)
    assert out.shape == (256, 512, 3) and out.dtype == np.uint8
    base = viz.upscale(frame, 4)
    changed = np.any(out != base, axis=-1)
    assert changed.sum() > 100
    # the path starts at the bottom of the image (in front of the ego) and goes up
    rows = np.nonzero(changed.any(axis=1))[0]
    assert rows.max() > 200 and rows.min() < 150
    # with an explicit camera and a ground-truth path too
    out2 = viz.frame_with_trajectory(
        frame, scene.future_poses(20), camera=scene.camera, ground_truth=scene.future_poses(20) * 0.9
    )
    assert not np.array_equal(out2, out)
    with pytest.raises(ValueError):
        viz.frame_with_trajectory(frame, scene.future_poses(20), camera=Camera(image_size=(32, 64)))


def test_frame_with_trajectory_behind_camera_is_clipped(scene):
    frame = scene.render(0)
    poses = np.array([[-5.0, 0.0, 0.0], [-2.0, 0.0, 0.0]] + [[2.0 * i, 0.0, 0.0] for i in range(1, 14)], np.float32)
    out = viz.frame_with_trajectory(frame, poses, scale=2)
    assert out.shape == (128, 256, 3)


@pytest.mark.slow
def test_demo_trajectory_figure_draws_the_true_path_once(tmp_path, monkeypatch):
    """``disk rollout`` (what ``make demo`` runs) draws the world's own path in trajectory.png: its
    length is the distance the ego drives in those frames (speed x time), not an integral of it."""
    from disk import cli

    drawn = {}
    save = viz._save_figure

    def capture(fig, path, *a, **k):
        if Path(path).name == "trajectory.png":
            for line in fig.axes[0].get_lines():
                drawn[line.get_label()] = np.asarray(line.get_xydata())  # (y, x) per point
        return save(fig, path, *a, **k)

    monkeypatch.setattr(viz, "_save_figure", capture)
    steps, seed = 8, 1_000_001
    assert (
        cli.main(
            [
                "rollout",
                "--steps",
                str(steps),
                "--seed",
                str(seed),
                "--model",
                "analytic",
                "--out",
                str(tmp_path / "demo"),
            ]
        )
        == 0
    )
    truth = drawn["ground truth"]
    assert len(truth) == steps + 1 and np.allclose(truth[0], 0.0)
    length = float(np.linalg.norm(np.diff(truth, axis=0), axis=1).sum())
    scene = Scene(seed)
    start = 9  # the context of the tiny and analytic models ends at frame 9
    driven = float(scene.trajectory.arc_length(start + steps) - scene.trajectory.arc_length(start))
    speed_time = sum(scene.speed(start + j) for j in range(1, steps + 1)) / scene.fps
    assert driven > 5.0
    assert length == pytest.approx(driven, rel=0.02)
    assert length == pytest.approx(speed_time, rel=0.05)


def test_skip_pattern_draws_the_steps_a_gate_variant_forwarded(tmp_path, monkeypatch):
    drawn = {}
    save = viz._save_figure

    def capture(fig, path, *a, **k):
        lines = [c for c in fig.axes[0].collections if c.get_label() == "safety gate"]
        drawn["x"] = sorted({float(seg[0][0]) for c in lines for seg in c.get_segments()})
        return save(fig, path, *a, **k)

    monkeypatch.setattr(viz, "_save_figure", capture)
    rec = _record(30)
    viz.plot_skip_pattern(rec, tmp_path / "paper.png")
    assert drawn["x"] == [float(i) for i, s in enumerate(rec["branches"]["trajectory"]["safety"]) if s]
    viz.plot_skip_pattern({**rec, "gate": "trajectory_to_vision_cap", "gate_steps": [7, 12]}, tmp_path / "cap.png")
    assert drawn["x"] == [7.0, 12.0]


# -- the pixels the figures promise ----------------------------------------------------------------
def _capture(monkeypatch):
    """The figures ``viz`` saves, kept for a look at their pixels after the PNG is written."""
    figs = []
    save = viz._save_figure

    def capture(fig, path, *a, **k):
        figs.append(fig)
        return save(fig, path, *a, **k)

    monkeypatch.setattr(viz, "_save_figure", capture)
    return figs


class _Pixels:
    """A drawn figure's RGB pixels, read at data coordinates of its first axes."""

    def __init__(self, fig):
        fig.canvas.draw()
        self.rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
        self.ax = fig.axes[0]

    def at(self, x, y, radius=0):
        px, py = self.ax.transData.transform((x, y))
        row, col = int(round(self.rgb.shape[0] - py)), int(round(px))
        return self.rgb[row - radius : row + radius + 1, col - radius : col + radius + 1].reshape(-1, 3)

    def column(self, x, y):
        return self.ax.transData.transform((x, y))[0]


def _rgb(hex_color):
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])


def _near(pixels, color, tol=40):
    """Whether any of ``pixels`` is within ``tol`` (max channel difference) of ``color``."""
    return bool((np.abs(pixels - np.asarray(color)).max(axis=-1) <= tol).any())


@pytest.mark.parametrize("k", [10, 40])
def test_skip_pattern_cells_have_the_compute_and_skip_colours(tmp_path, monkeypatch, k):
    figs = _capture(monkeypatch)
    rec = _record(k, seed=3)
    rec["warmup"] = 3
    viz.plot_skip_pattern(rec, tmp_path / "skip.png")
    px = _Pixels(figs[-1])
    skip = _rgb(viz.SKIP_COLOR)
    for branch, y in (("trajectory", 1.0), ("vision", 0.0)):
        compute = _rgb(viz.BRANCH_COLORS[branch])
        for i, d in enumerate(rec["branches"][branch]["decisions"]):
            centre = px.at(i, y)
            if d == "compute":
                assert _near(centre, compute, 25) and not _near(centre, skip, 25), (branch, i, centre)
            else:
                assert _near(centre, skip, 25) and not _near(centre, compute, 60), (branch, i, centre)
    # the warm-up steps shaded between the rows, the others white
    shade = 0.75 * 255 + 0.25 * _rgb("#f2c14e")
    assert _near(px.at(0.5, 0.5), shade, 6) and _near(px.at(1.5, 0.5), shade, 6)
    assert _near(px.at(k - 1.5, 0.5), (255, 255, 255), 3)


def test_skip_pattern_without_computes_draws_no_compute_dot(tmp_path, monkeypatch):
    figs = _capture(monkeypatch)
    rec = _record(12, gate="none")
    rec["branches"]["vision"]["decisions"] = ["skip"] * 12
    rec["warmup"] = 0
    viz.plot_skip_pattern(rec, tmp_path / "skip.png")
    px = _Pixels(figs[-1])
    red = _rgb(viz.BRANCH_COLORS["vision"])
    assert not any(_near(px.at(i, 0.0, radius=3), red, 60) for i in range(12))
    assert all(_near(px.at(i, 0.0), _rgb(viz.SKIP_COLOR), 25) for i in range(12))


def test_trajectory_figure_draws_the_path_where_it_is(tmp_path, monkeypatch, scene):
    figs = _capture(monkeypatch)
    deltas = scene.delta_poses(10, 40)  # a left curve: the path ends to the left of where it starts
    route = np.concatenate((np.zeros((1, 3)), integrate_deltas(deltas.astype(np.float64))))
    assert route[-1, 1] > 5.0
    viz.plot_trajectory(deltas, tmp_path / "traj.png")
    px = _Pixels(figs[-1])
    blue = _rgb("#1f77b4")
    assert all(_near(px.at(y, x, radius=1), blue, 30) for x, y, _ in route[3:]), "predicted path not drawn at its poses"
    assert _near(px.at(0.0, 0.0), _rgb("#2ca02c"), 30)  # the start marker
    # left is on the left: the end of a left curve lies left of the start
    assert px.column(route[-1, 1], route[-1, 0]) < px.column(0.0, 0.0) - 20
    # nothing drawn where the mirrored path (a right curve) would be
    far = [(x, -y) for x, y, _ in route[20:]]
    assert not any(_near(px.at(y, x, radius=1), blue, 60) for x, y in far)

    # the ground truth, dashed, along its own poses (the mirrored path here)
    truth = route[1:].copy()
    truth[:, 1] *= -1
    viz.plot_trajectory(deltas, tmp_path / "gt.png", ground_truth=truth)
    px = _Pixels(figs[-1])
    grey = _rgb("#333333")
    hits = [_near(px.at(y, x, radius=3), grey, 40) for x, y, _ in truth[5:]]
    assert np.mean(hits) > 0.9, "ground truth not drawn along its poses"
