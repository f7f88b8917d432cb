"""A quick sanity evaluation of one rollout step with the real sampler.

:func:`evaluate_one_step` takes validation windows (scenes + current frames), samples the next
frame and the trajectory with :class:`disk.orchestration.RolloutEngine` (policy ``none``, K Euler
steps) and reports

- frame MSE (pixels in [0, 1]) and PSNR against the real next frame, beside two baselines: copying
  the last context frame, and copying the next frame of another window (another scene);
- trajectory L2 (x, y in metres) at 1 / 2 / 3 s against the real future poses, beside a
  constant-velocity baseline (the last delta pose repeated).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from ..evaluation.running import constant_velocity

HORIZONS_S = (1.0, 2.0, 3.0)


def _scene(s, image_size):
    if hasattr(s, "context") and hasattr(s, "future_poses"):
        return s
    from .data import _make_scene

    return _make_scene(int(s), image_size)


def _psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else 10.0 * math.log10(1.0 / mse)


def evaluate_one_step(
    model,
    scenes: Sequence[int | object],
    indices: Sequence[int] = (30, 60),
    diffusion_steps: int = 20,
    seed: int = 0,
    batch: int = 8,
    fps: float = 5.0,
) -> dict[str, float]:
    """One sampled rollout step on every window ``(scene, index)`` of ``scenes x indices``
    (``scenes``: ``Scene`` objects or seeds). Returns mean metrics (see the module docstring)."""
    from disk_client.protocol import DiskConfig

    from ..orchestration import RolloutEngine

    image_size = model.codec.image_size
    ctx_frames, horizon = model.context_frames, model.traj_len
    frames, poses, target, future = [], [], [], []
    for s in scenes:
        sc = _scene(s, image_size)
        for i in indices:
            f, p = sc.context(int(i), ctx_frames)
            frames.append(f)
            poses.append(p)
            target.append(sc.frames(int(i) + 1, 1)[0])
            future.append(sc.future_poses(int(i), horizon))
    frames_t = torch.from_numpy(np.stack(frames))
    poses_t = torch.from_numpy(np.stack(poses)).float()
    target_np = np.stack(target).astype(np.float32) / 255.0
    future_np = np.stack(future).astype(np.float64)
    n = frames_t.shape[0]

    engine = RolloutEngine(model)
    cfg = DiskConfig(policy="none", diffusion_steps=int(diffusion_steps))
    pred_frames, pred_traj = [], []
    for a in range(0, n, batch):
        b = slice(a, min(n, a + batch))
        state = engine.start(frames_t[b], poses_t[b], [seed + k for k in range(b.start, b.stop)])
        res = engine.step(state, cfg)
        pred_frames.append(res.frames.numpy().astype(np.float32) / 255.0)
        pred_traj.append(res.trajectory.numpy().astype(np.float64))
    pf = np.concatenate(pred_frames)
    pt = np.concatenate(pred_traj)

    last = frames_t[:, -1].numpy().astype(np.float32) / 255.0
    other = np.roll(target_np, 1, axis=0) if n > 1 else np.zeros_like(target_np)

    def mse(a, b):
        return float(((a - b) ** 2).mean())

    out: dict[str, float] = {"windows": int(n), "diffusion_steps": int(diffusion_steps)}
    out["frame_mse"] = mse(pf, target_np)
    out["frame_psnr"] = _psnr(out["frame_mse"])
    out["copy_last_mse"] = mse(last, target_np)
    out["copy_last_psnr"] = _psnr(out["copy_last_mse"])
    out["other_scene_mse"] = mse(other, target_np)
    out["other_scene_psnr"] = _psnr(out["other_scene_mse"])
    cv = constant_velocity(poses_t[:, -1].numpy(), horizon)
    for h in HORIZONS_S:
        k = int(round(h * fps)) - 1
        if k >= horizon:
            continue
        l2 = np.linalg.norm(pt[:, k, :2] - future_np[:, k, :2], axis=-1).mean()
        l2cv = np.linalg.norm(cv[:, k, :2] - future_np[:, k, :2], axis=-1).mean()
        out[f"traj_l2_{h:g}s"] = float(l2)
        out[f"cv_l2_{h:g}s"] = float(l2cv)
    out["yaw_err_3s_deg"] = float(np.abs(pt[:, -1, 2] - future_np[:, -1, 2]).mean())
    return out
