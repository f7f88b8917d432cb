"""Output writers of rollouts: frames, videos, skip-pattern figures, trajectory plots, overlays.

No CLI code here (``disk rollout`` calls these). Figures use matplotlib's object-oriented API on the
Agg canvas (``matplotlib.backends.backend_agg``) and never touch pyplot's global backend, so they
are safe headless and inside processes that use another backend.

Frames are ``uint8 [n, H, W, 3]`` (or one ``[H, W, 3]``); float frames in ``[0, 1]`` and torch
tensors are accepted and converted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera
from .geometry import compose, integrate_deltas

__all__ = [
    "to_uint8",
    "upscale",
    "save_frames_png",
    "save_gif",
    "save_video",
    "plot_skip_pattern",
    "plot_trajectory",
    "frame_with_trajectory",
]


# -- frames ---------------------------------------------------------------------------------------
def _numpy(a: Any) -> np.ndarray:
    if type(a).__module__.startswith("torch"):
        a = a.detach().cpu().numpy()
    return np.asarray(a)


def to_uint8(frames: Any) -> np.ndarray:
    """Frames as ``uint8 [n, H, W, 3]``: one frame ``[H, W, 3]`` gains a leading axis, floats are
    read as ``[0, 1]``, grey ``[.., H, W]`` or ``[.., H, W, 1]`` frames are repeated to RGB."""
    a = _numpy(frames)
    if a.ndim == 2 or (a.ndim == 3 and a.shape[-1] not in (1, 3)):
        a = a[..., None]
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[-1] not in (1, 3):
        raise ValueError(f"frames must be [n, H, W, 3] (or one [H, W, 3]), got shape {a.shape}")
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating):
            a = np.clip(np.nan_to_num(a) * 255.0 + 0.5, 0, 255)
        a = np.clip(a, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscale of ``[..., H, W, C]`` by an integer factor."""
    scale = int(scale)
    if scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    if scale == 1:
        return frames
    return np.repeat(np.repeat(frames, scale, axis=-3), scale, axis=-2)


def _number_width(n: int) -> int:
    return max(3, len(str(max(n - 1, 0))))


def save_frames_png(frames: Any, out_dir: str | Path, prefix: str = "frame", scale: int = 1) -> list[Path]:
    """Write ``prefix_000.png, prefix_001.png, ...`` into ``out_dir`` (created if needed).

    ``scale`` = 1 (default) writes the raw frames; ``scale`` > 1 writes *only* nearest-neighbour
    upscaled copies (for viewing) under the same names. To keep both, call twice with different
    ``prefix`` or ``out_dir``. Returns the written paths in frame order."""
    from PIL import Image

    imgs = upscale(to_uint8(frames), scale)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    width = _number_width(len(imgs))
    paths = []
    for i, img in enumerate(imgs):
        p = out / f"{prefix}_{i:0{width}d}.png"
        Image.fromarray(img).save(p)
        paths.append(p)
    return paths


def save_gif(frames: Any, path: str | Path, fps: float = 5, scale: int = 4) -> Path:
    """An animated, looping GIF (Pillow), nearest-neighbour upscaled by ``scale``."""
    from PIL import Image

    imgs = upscale(to_uint8(frames), scale)
    if len(imgs) == 0:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pil = [Image.fromarray(img) for img in imgs]
    duration = max(int(round(1000.0 / float(fps))), 20)
    pil[0].save(path, format="GIF", save_all=True, append_images=pil[1:], duration=duration, loop=0)
    return path


def _even(imgs: np.ndarray) -> np.ndarray:
    """Pad ``[n, H, W, 3]`` by edge replication to even H and W (yuv420p needs them)."""
    ph, pw = imgs.shape[1] % 2, imgs.shape[2] % 2
    if ph or pw:
        imgs = np.pad(imgs, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
    return imgs


def _write_mp4(imgs: np.ndarray, path: Path, fps: float) -> None:
    import av

    imgs = _even(imgs)
    rate = Fraction(float(fps)).limit_denominator(1000)
    container = av.open(str(path), mode="w")
    try:
        stream = None
        for codec in ("libx264", "h264", "mpeg4"):
            try:
                stream = container.add_stream(codec, rate=rate)
                break
            except Exception:  # codec missing from this PyAV build: try the next
                continue
        if stream is None:
            raise RuntimeError("no H.264 or MPEG-4 encoder in this PyAV build")
        stream.width = int(imgs.shape[2])
        stream.height = int(imgs.shape[1])
        stream.pix_fmt = "yuv420p"
        if stream.codec_context.name == "libx264":
            stream.options = {"crf": "18", "preset": "medium"}
        else:
            stream.bit_rate = 4_000_000
        for img in imgs:
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()


def save_video(frames: Any, path: str | Path, fps: float = 5, scale: int = 4, fmt: str | None = None) -> Path:
    """Write a video of the frames, nearest-neighbour upscaled by ``scale``.

    MP4 (H.264 via PyAV's libx264, else MPEG-4 Part 2; yuv420p; sizes padded to even) when ``av``
    is importable, else an animated GIF (Pillow). ``fmt`` (``"mp4"`` or ``"gif"``) forces one.
    The suffix of ``path`` is replaced by the written format's; the written path is returned."""
    imgs = upscale(to_uint8(frames), scale)
    if len(imgs) == 0:
        raise ValueError("no frames to write")
    if fmt is None:
        try:
            import av  # noqa: F401

            fmt = "mp4"
        except ImportError:
            fmt = "gif"
    fmt = fmt.lower().lstrip(".")
    if fmt not in ("mp4", "gif"):
        raise ValueError(f"fmt must be 'mp4' or 'gif', got {fmt!r}")
    path = Path(path).with_suffix("." + fmt)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "gif":
        return save_gif(imgs, path, fps=fps, scale=1)
    _write_mp4(imgs, path, fps)
    return path


# -- figures --------------------------------------------------------------------------------------
def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _save_figure(fig, path: str | Path, dpi: int = 150) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def _decisions(branch: Mapping[str, Any], name: str) -> np.ndarray:
    raw = list(branch.get("decisions", []))
    out = []
    for d in raw:
        if isinstance(d, str):
            if d not in ("compute", "skip"):
                raise ValueError(f"{name}: decisions must be 'compute' or 'skip', got {d!r}")
            out.append(d == "compute")
        else:
            out.append(bool(d))
    return np.array(out, dtype=bool)


def _leading_true(a: np.ndarray) -> int:
    return int(a.size if a.all() else np.argmin(a))


BRANCH_COLORS = {"trajectory": "#1f77b4", "vision": "#d62728"}
SKIP_COLOR = "#888888"


def plot_skip_pattern(
    step_record: Mapping[str, Any],
    path: str | Path,
    title: str | None = None,
    warmup: int | None = None,
) -> Path:
    """The compute/skip pattern of one rollout step over its K diffusion steps (as Figure 4 of the
    DISK paper): Trajectory on top, Vision below; a filled dot = compute, an ``x`` = skip; dotted
    vertical lines from the trajectory row to the vision row where the safety gate triggered (the
    trajectory's safety flag is true and ``gate`` is not ``"none"``); warm-up steps shaded; and
    "Compute: c, Skip: u" per row.

    ``step_record``: ``{"step", "gate", "branches": {"trajectory": {"decisions", "safety"},
    "vision": {...}}}`` and optionally ``gate_steps`` (the steps the gate forced; default: the
    trajectory's safety flags); decisions are ``"compute"``/``"skip"`` (or booleans, True = compute).
    Warm-up: ``warmup`` if given, else ``step_record["warmup"]`` if present, else the leading run
    of steps whose safety flags are true in both branches (warm-up steps always are)."""
    dec, gate, gated, warmup = _skip_record(step_record, warmup)
    k = dec["trajectory"].size
    width = float(np.clip(2.5 + 0.11 * k, 6.0, 16.0))
    fig = _figure(width, 2.5)
    ax = fig.add_subplot(1, 1, 1)
    _draw_skip_grid(ax, dec, gated, warmup)
    _skip_axes(ax, k)
    step = step_record.get("step")
    if title is None:
        title = f"Skip pattern, rollout step {step}" if step is not None else "Skip pattern"
        title += f" (K={k}, gate: {gate})"
    ax.set_title(title, fontsize=10)
    _skip_legend(ax)
    return _save_figure(fig, path)


def _skip_record(
    step_record: Mapping[str, Any], warmup: int | None
) -> tuple[dict[str, np.ndarray], str, np.ndarray, int]:
    """A step record's decisions per branch (bool [K], True = compute), gate, gated steps and
    warm-up (see :func:`plot_skip_pattern`), checked."""
    branches = step_record.get("branches")
    if not isinstance(branches, Mapping) or "trajectory" not in branches or "vision" not in branches:
        raise ValueError("step_record['branches'] must hold 'trajectory' and 'vision'")
    dec = {b: _decisions(branches[b], b) for b in ("trajectory", "vision")}
    k = dec["trajectory"].size
    if k == 0 or dec["vision"].size != k:
        raise ValueError(f"both branches need the same, non-zero number of decisions, got {k} and {dec['vision'].size}")
    safety = {}
    for b in ("trajectory", "vision"):
        s = branches[b].get("safety")
        s = np.zeros(k, dtype=bool) if s is None else np.array([bool(x) for x in s], dtype=bool)
        if s.size != k:
            raise ValueError(f"{b}: {s.size} safety flags for {k} decisions")
        safety[b] = s
    gate = str(step_record.get("gate", "none"))
    gated = np.nonzero(safety["trajectory"])[0] if gate != "none" else np.zeros(0, dtype=int)
    if "gate_steps" in step_record:  # the steps the gate forwarded (a gate variant forwards only some flags)
        gated = np.asarray(step_record["gate_steps"], dtype=int).reshape(-1)
    if warmup is None:
        warmup = step_record.get("warmup")
    if warmup is None:
        warmup = _leading_true(safety["trajectory"] & safety["vision"])
    return dec, gate, gated, int(min(max(int(warmup), 0), k))


_SKIP_ROWS = {"trajectory": 1.0, "vision": 0.0}  # each branch's row (y) in the skip-pattern figure


def _draw_skip_grid(ax: Any, dec: Mapping[str, np.ndarray], gated: np.ndarray, warmup: int) -> None:
    """The decision grid: the warm-up span, the gate's lines, a dot (compute) or an ``x`` (skip) per
    step and branch, and each row's "Compute: c, Skip: u"."""
    k = dec["trajectory"].size
    ms = float(np.clip(260.0 / k, 2.2, 8.0))
    rows = _SKIP_ROWS
    steps = np.arange(k)
    if warmup:
        ax.axvspan(-0.5, warmup - 0.5, color="#f2c14e", alpha=0.25, lw=0, label=f"warm-up ({warmup})")
    if gated.size:
        ax.vlines(
            gated,
            rows["vision"],
            rows["trajectory"],
            colors="#444444",
            linestyles=":",
            lw=1.0,
            label="safety gate",
            zorder=1,
        )
    for b, y in rows.items():
        c = dec[b]
        col = BRANCH_COLORS[b]
        ax.plot(steps[c], np.full(int(c.sum()), y), "o", ms=ms, color=col, mec=col, zorder=3)
        ax.plot(
            steps[~c], np.full(int((~c).sum()), y), "x", ms=ms * 1.1, mew=max(0.8, ms / 5), color=SKIP_COLOR, zorder=3
        )
        ax.annotate(
            f"Compute: {int(c.sum())}, Skip: {int((~c).sum())}",
            xy=(1.01, y),
            xycoords=("axes fraction", "data"),
            va="center",
            ha="left",
            fontsize=9,
            color=col,
        )


def _skip_axes(ax: Any, k: int) -> None:
    """The skip-pattern axes over K diffusion steps: the branch rows, the step ticks, the grid."""
    ax.set_yticks([_SKIP_ROWS["vision"], _SKIP_ROWS["trajectory"]], ["Vision", "Trajectory"])
    ax.set_ylim(-0.6, 1.6)
    ax.set_xlim(-0.5 - 0.01 * k, k - 0.5 + 0.01 * k)
    if k <= 20:
        ax.set_xticks(np.arange(k))
    else:
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(nbins=20, steps=[1, 2, 5, 10], integer=True))
    ax.set_xlabel("diffusion step")
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.grid(axis="x", color="#eeeeee", lw=0.5, zorder=0)


def _skip_legend(ax: Any) -> None:
    """The legend below the axes: the warm-up and gate entries (where drawn), compute and skip."""
    from matplotlib.lines import Line2D

    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="", marker="o", ms=6, color="#444444", label="compute"),
        Line2D([], [], ls="", marker="x", ms=6, mew=1.5, color=SKIP_COLOR, label="skip"),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.32), ncol=4, fontsize=8, frameon=False)


def _path_from_deltas(deltas: np.ndarray) -> np.ndarray:
    """Poses ``[n + 1, 3]`` from the origin through the integrated deltas."""
    poses = integrate_deltas(np.asarray(deltas, dtype=np.float64))
    return np.concatenate((np.zeros((1, 3)), poses), axis=0)


def plot_trajectory(
    poses_per_step: Any,
    path: str | Path,
    ground_truth: Any = None,
    title: str | None = None,
) -> Path:
    """The ego path of a rollout, top-down (x forward up, y lateral with left to the left).

    ``poses_per_step``: the per-step predicted delta poses ``[n, 3]`` (the motion executed at each
    rollout step, in the previous frame), integrated with :func:`integrate_deltas` from the
    origin; or the per-step predicted futures ``[n, T, 3]`` (relative to each step's frame): the
    path then follows their first poses and each step's full prediction is drawn faintly.
    ``ground_truth``: the true path, poses ``[m, 3]`` relative to the start frame (as
    :meth:`Scene.future_poses` gives them), drawn as they are from the origin (not integrated)."""
    pred = _numpy(poses_per_step).astype(np.float64)
    plans = None
    if pred.ndim == 3:
        plans = pred
        pred = pred[:, 0, :]
    if pred.ndim != 2 or pred.shape[-1] != 3:
        raise ValueError(f"poses_per_step must be [n, 3] or [n, T, 3], got shape {pred.shape}")
    route = _path_from_deltas(pred)
    fig = _figure(5.5, 5.5)
    ax = fig.add_subplot(1, 1, 1)
    allx, ally = [route[:, 0]], [route[:, 1]]
    if plans is not None:
        for i in range(plans.shape[0]):
            fut = compose(route[i], plans[i])
            seg = np.concatenate((route[i : i + 1], fut))
            ax.plot(seg[:, 1], seg[:, 0], "-", color="#1f77b4", alpha=0.15, lw=0.8, zorder=1)
            allx.append(seg[:, 0])
            ally.append(seg[:, 1])
    if ground_truth is not None:
        gt = np.concatenate((np.zeros((1, 3)), _numpy(ground_truth).astype(np.float64).reshape(-1, 3)), axis=0)
        ax.plot(gt[:, 1], gt[:, 0], "--", color="#333333", lw=1.5, label="ground truth", zorder=4)
        allx.append(gt[:, 0])
        ally.append(gt[:, 1])
    ax.plot(route[:, 1], route[:, 0], "-o", color="#1f77b4", ms=2.5, lw=1.8, label="predicted", zorder=3)
    ax.plot([0], [0], "^", color="#2ca02c", ms=9, label="start", zorder=5)
    ax.set_xlabel("y lateral [m] (left +)")
    ax.set_ylabel("x forward [m]")
    # a square window around everything drawn, at equal scale
    xs, ys = np.concatenate(allx), np.concatenate(ally)
    r = 0.54 * max(float(np.ptp(xs)), float(np.ptp(ys)), 10.0) + 1.0
    xc, yc = 0.5 * (xs.max() + xs.min()), 0.5 * (ys.max() + ys.min())
    ax.set_xlim(yc + r, yc - r)  # inverted: positive y (left) on the left
    ax.set_ylim(xc - r, xc + r)
    ax.set_aspect("equal", adjustable="box")
    ax.grid(color="#e5e5e5", lw=0.6)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or f"Ego path ({len(pred)} steps)", fontsize=10)
    return _save_figure(fig, path)


# -- overlay --------------------------------------------------------------------------------------
def _clip_near(points: np.ndarray, depth: np.ndarray, near: float) -> list[np.ndarray]:
    """Split an ego-frame polyline ``[n, 3]`` into the runs in front of the plane
    ``depth = near`` (segments crossing it are cut exactly: depth is affine along a segment)."""
    runs: list[list[np.ndarray]] = []
    cur: list[np.ndarray] = []
    for i in range(len(points)):
        inside = depth[i] >= near
        if i > 0 and (depth[i - 1] >= near) != inside:
            t = (near - depth[i - 1]) / (depth[i] - depth[i - 1])
            cross = points[i - 1] + t * (points[i] - points[i - 1])
            if inside:
                cur = [cross]
            else:
                cur.append(cross)
                runs.append(cur)
                cur = []
        if inside:
            cur.append(points[i])
    if cur:
        runs.append(cur)
    return [np.array(r) for r in runs if len(r) >= 2]


def frame_with_trajectory(
    frame: Any,
    future_poses: Any,
    camera: Camera | None = None,
    scale: int = 4,
    color: Sequence[int] = (255, 70, 30),
    ground_truth: Any = None,
    gt_color: Sequence[int] = (40, 170, 255),
    line_width: int | None = None,
) -> np.ndarray:
    """The frame upscaled by ``scale`` with the future poses ``[T, 3]`` (relative to this frame)
    drawn on the ground plane as a polyline from the ego, projected with ``camera`` (the
    renderer's pinhole model; default: :class:`Camera` for the frame's size). Optional
    ``ground_truth`` poses ``[T, 3]`` are drawn too. Returns ``uint8 [H*scale, W*scale, 3]``."""
    from PIL import Image, ImageDraw

    img = to_uint8(frame)
    if img.shape[0] != 1:
        raise ValueError("frame_with_trajectory takes one frame [H, W, 3]")
    img = img[0]
    h, w = img.shape[:2]
    cam = camera or Camera(image_size=(h, w))
    if tuple(cam.image_size) != (h, w):
        raise ValueError(f"camera image_size {tuple(cam.image_size)} does not match the frame ({h}, {w})")
    scale = int(scale)
    big = Image.fromarray(upscale(img, scale))
    draw = ImageDraw.Draw(big)
    lw = int(line_width) if line_width else max(1, scale // 2 + 1)
    near = 0.5

    def polyline(poses: Any, col: Sequence[int]) -> None:
        p = _numpy(poses).astype(np.float64).reshape(-1, 3)
        pts = np.concatenate((np.zeros((1, 3)), np.stack((p[:, 0], p[:, 1], np.zeros(len(p))), -1)))
        _, depth = cam.project(pts)
        for run in _clip_near(pts, depth, near):
            uv, _ = cam.project(run)
            xy = (uv + 0.5) * scale - 0.5
            xy = np.clip(xy, -4.0 * w * scale, 4.0 * w * scale)
            draw.line([tuple(q) for q in xy], fill=tuple(col), width=lw, joint="curve")
        uv, depth = cam.project(pts[1:])
        r = max(1.0, lw * 0.9)
        for (u, v), z in zip((uv + 0.5) * scale - 0.5, depth):
            if z >= near:
                draw.ellipse([u - r, v - r, u + r, v + r], fill=tuple(col))

    if ground_truth is not None:
        polyline(ground_truth, gt_color)
    polyline(future_poses, color)
    return np.asarray(big, dtype=np.uint8).copy()
