"""Training data for the tiny world model: pre-rendered procedural scenes held in memory.

:class:`SceneBank` renders ``frames_per_scene`` consecutive frames of each of ``num_scenes`` scenes
once (at the scenes' 5 Hz) into one ``uint8 [S, F, H, W, 3]`` array, with the per-frame delta poses
``float32 [S, F, 3]`` and, for every frame, the 15 future poses ``float32 [S, F, 15, 3]``. Each
scene starts at a frame offset drawn from the bank's seed, so different parts of the road (curves,
speed changes) are seen. Rendering is spread over worker processes (one per core by default).

:meth:`SceneBank.sample` draws a batch of training windows at random current frames ``i``
(deterministic given a ``numpy.random.Generator``). A window holds

- ``frames``  uint8 ``[b, 10, H, W, 3]``: context frames ``i-9 .. i``;
- ``poses``   float32 ``[b, 10, 3]``: their delta poses (ego motion into each frame);
- ``target``  uint8 ``[b, H, W, 3]``: frame ``i+1``;
- ``future``  float32 ``[b, 15, 3]``: poses of frames ``i+1 .. i+15`` relative to frame ``i``
  (exactly ``Scene.future_poses(i)``);
- for the chain-of-forward replacement, the context one frame earlier: ``prev_frames``
  (frames ``i-10 .. i-1``), ``prev_poses`` and ``prev_future`` (``Scene.future_poses(i-1)``).

With a learnt (frozen) codec the bank encodes every frame once (:meth:`SceneBank.attach_latents`);
windows then also carry ``latents``, ``target_latent`` and ``prev_latents``, and the training never
touches pixels. :meth:`SceneBank.save` / :meth:`SceneBank.load` keep a bank (and its latents) on
disk, so a resumed training run does not render again.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from multiprocessing.context import BaseContext
from multiprocessing.pool import Pool
from pathlib import Path

import numpy as np
import torch

CONTEXT = 10
HORIZON = 15


def training_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """``n`` scene seeds of ``split`` ("train" / "val"): ``disk.world.split_seeds`` where it exists,
    else ``range(0, n)`` for train and ``range(1_000_000, 1_000_000 + n)`` for val."""
    try:
        from disk import world

        fn = getattr(world, "split_seeds", None)
    except Exception:  # pragma: no cover - the world package always imports
        fn = None
    if fn is not None:
        try:
            seeds = [int(s) for s in fn(split, n + offset)]
            return seeds[offset : offset + n]
        except TypeError:
            pass
    base = 0 if split == "train" else 1_000_000
    return list(range(base + offset, base + offset + n))


def _make_scene(seed: int, image_size):
    from disk.world import Scene

    try:
        return Scene(seed, image_size=tuple(image_size), cache_frames=0)
    except TypeError:  # a Scene without the cache option
        return Scene(seed, image_size=tuple(image_size))


def _render_one(args) -> tuple:
    """Worker: ``(seed, frames_per_scene, image_size, offset_key)`` -> (frames, deltas, futures, start)."""
    seed, count, image_size, key = args
    scene = _make_scene(seed, image_size)
    n = scene.num_frames
    need = count + HORIZON  # frames 0 .. count-1 rendered, future poses up to count-1+15
    if n < need + 1:
        raise ValueError(f"scene {seed} has {n} frames, a bank of {count} frames needs {need + 1}")
    # a start offset that leaves room for the future poses of the last rendered frame
    rng = np.random.default_rng([int(key), int(seed)])
    start = int(rng.integers(0, n - need)) if key >= 0 else 0
    frames = scene.frames(start, count)
    deltas = scene.delta_poses(start, count) if start > 0 else _deltas_from_zero(scene, count)
    futures = np.stack([scene.future_poses(start + j, HORIZON) for j in range(count)])
    return frames, deltas.astype(np.float32), futures.astype(np.float32), start


def _deltas_from_zero(scene, count: int) -> np.ndarray:
    try:
        return scene.delta_poses(0, count)
    except IndexError:  # frame 0 has no predecessor in this Scene: repeat the first motion
        d = scene.delta_poses(1, count - 1)
        return np.concatenate([d[:1], d], axis=0)


@dataclass
class Batch:
    frames: torch.Tensor  # uint8 [b, 10, H, W, 3]
    poses: torch.Tensor  # float32 [b, 10, 3]
    target: torch.Tensor  # uint8 [b, H, W, 3]
    future: torch.Tensor  # float32 [b, 15, 3]
    prev_frames: torch.Tensor  # uint8 [b, 10, H, W, 3]
    prev_poses: torch.Tensor  # float32 [b, 10, 3]
    prev_future: torch.Tensor  # float32 [b, 15, 3]
    scene: np.ndarray  # int [b]: index into the bank
    index: np.ndarray  # int [b]: scene frame index i of the current frame
    latents: torch.Tensor | None = None  # float32 [b, 10, tokens, C] (a bank with latents)
    target_latent: torch.Tensor | None = None  # float32 [b, tokens, C]
    prev_latents: torch.Tensor | None = None  # float32 [b, 10, tokens, C]

    @property
    def size(self) -> int:
        return int(self.frames.shape[0])


class SceneBank:
    """``num_scenes`` scenes x ``frames_per_scene`` frames rendered once into memory."""

    def __init__(
        self,
        seeds: Sequence[int],
        frames_per_scene: int = 80,
        image_size=(64, 128),
        workers: int | None = None,
        offset_seed: int = 0,
        progress: bool = False,
    ):
        self.seeds = [int(s) for s in seeds]
        self.frames_per_scene = int(frames_per_scene)
        if self.frames_per_scene < CONTEXT + 2:
            raise ValueError(f"frames_per_scene must be >= {CONTEXT + 2}")
        self.image_size = tuple(int(v) for v in image_size)
        s, f = len(self.seeds), self.frames_per_scene
        h, w = self.image_size
        self.frames = np.empty((s, f, h, w, 3), dtype=np.uint8)
        self.deltas = np.empty((s, f, 3), dtype=np.float32)
        self.futures = np.empty((s, f, HORIZON, 3), dtype=np.float32)
        self.starts = np.empty(s, dtype=np.int64)
        self.latents: torch.Tensor | None = None
        if s == 0:  # an empty shell, filled by load()
            return
        jobs = [(seed, f, self.image_size, int(offset_seed)) for seed in self.seeds]
        if workers is None:
            workers = min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 2, 2)
        workers = max(1, min(int(workers), len(jobs)))
        results: Iterable[tuple]
        pool: Pool | None
        if workers == 1:
            results = map(_render_one, jobs)
            pool = None
        else:
            ctx: BaseContext
            try:
                ctx = mp.get_context("fork")
            except ValueError:  # pragma: no cover - no fork on this platform
                ctx = mp.get_context()
            pool = ctx.Pool(workers)
            results = pool.imap(_render_one, jobs, chunksize=1)
        if progress:
            from tqdm import tqdm

            results = tqdm(
                results, total=len(jobs), desc="rendering scenes", unit="scene", disable=None
            )  # stderr; off when not a terminal
        try:
            for k, (fr, de, fu, st) in enumerate(results):
                self.frames[k], self.deltas[k], self.futures[k], self.starts[k] = fr, de, fu, st
        finally:
            if pool is not None:
                pool.close()
                pool.join()

    # -- latents and the on-disk copy -------------------------------------------------------------
    @torch.no_grad()
    def attach_latents(self, codec, batch: int = 64) -> None:
        """Encodes every frame with ``codec`` into ``latents`` (float32 ``[S, F, tokens, C]``)."""
        s, f, h, w, _ = self.frames.shape
        flat = self.frames.reshape(s * f, h, w, 3)
        parts = []
        for a in range(0, len(flat), batch):
            x = torch.from_numpy(flat[a : a + batch]).permute(0, 3, 1, 2).float() / 255.0
            parts.append(codec.encode(x))
        lat = torch.cat(parts)
        self.latents = lat.reshape(s, f, *lat.shape[1:]).contiguous()

    def save(self, path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(
            {
                "seeds": self.seeds,
                "frames_per_scene": self.frames_per_scene,
                "image_size": self.image_size,
                "frames": torch.from_numpy(self.frames),
                "deltas": torch.from_numpy(self.deltas),
                "futures": torch.from_numpy(self.futures),
                "starts": torch.from_numpy(self.starts),
                "latents": self.latents,
            },
            tmp,
        )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path) -> SceneBank:
        d = torch.load(path, weights_only=False)
        bank = cls([], d["frames_per_scene"], image_size=d["image_size"])
        bank.seeds = list(d["seeds"])
        bank.frames, bank.deltas = d["frames"].numpy(), d["deltas"].numpy()
        bank.futures, bank.starts = d["futures"].numpy(), d["starts"].numpy()
        bank.latents = d["latents"]
        return bank

    # -- bookkeeping ---------------------------------------------------------------------------
    @property
    def num_scenes(self) -> int:
        return len(self.seeds)

    @property
    def nbytes(self) -> int:
        lat = 0 if self.latents is None else self.latents.numel() * self.latents.element_size()
        return int(self.frames.nbytes + self.deltas.nbytes + self.futures.nbytes + lat)

    def memory_report(self) -> str:
        return (
            f"{self.num_scenes} scenes x {self.frames_per_scene} frames "
            f"({self.frames.shape[2]}x{self.frames.shape[3]}): {self.nbytes / 2**20:.1f} MiB"
        )

    @property
    def first_index(self) -> int:
        """The smallest bank index usable as the current frame (it needs 10 frames before it for
        the chain-of-forward context)."""
        return CONTEXT

    @property
    def last_index(self) -> int:
        """The largest usable current frame (its next frame is the last rendered one)."""
        return self.frames_per_scene - 2

    def windows_per_scene(self) -> int:
        return self.last_index - self.first_index + 1

    def scene_index(self, k: int, j: int) -> int:
        """The ``Scene`` frame index of bank frame ``j`` of scene ``k``."""
        return int(self.starts[k]) + int(j)

    # -- windows -------------------------------------------------------------------------------
    def window(self, scenes: np.ndarray, idx: np.ndarray) -> Batch:
        """The windows whose current frame is bank frame ``idx[n]`` of scene ``scenes[n]``."""
        scenes = np.asarray(scenes, dtype=np.int64)
        idx = np.asarray(idx, dtype=np.int64)
        if np.any(idx < self.first_index) or np.any(idx > self.last_index):
            raise IndexError(f"window index out of [{self.first_index}, {self.last_index}]")
        ctx = idx[:, None] + np.arange(-CONTEXT + 1, 1)[None, :]  # i-9 .. i
        prev = ctx - 1  # i-10 .. i-1
        sc = scenes[:, None]
        t = torch.from_numpy
        lat = {}
        if self.latents is not None:
            L = self.latents
            sct, ctxt = torch.from_numpy(sc), torch.from_numpy(ctx)
            lat = {
                "latents": L[sct, ctxt],
                "target_latent": L[torch.from_numpy(scenes), torch.from_numpy(idx + 1)],
                "prev_latents": L[sct, ctxt - 1],
            }
        return Batch(
            frames=t(self.frames[sc, ctx]),
            poses=t(self.deltas[sc, ctx]),
            target=t(self.frames[scenes, idx + 1]),
            future=t(self.futures[scenes, idx]),
            prev_frames=t(self.frames[sc, prev]),
            prev_poses=t(self.deltas[sc, prev]),
            prev_future=t(self.futures[scenes, idx - 1]),
            scene=scenes,
            index=idx,
            **lat,
        )

    def sample(self, rng: np.random.Generator, batch_size: int) -> Batch:
        """``batch_size`` windows at uniformly random scenes and current frames."""
        scenes = rng.integers(0, self.num_scenes, size=batch_size)
        idx = rng.integers(self.first_index, self.last_index + 1, size=batch_size)
        return self.window(scenes, idx)

    def fixed_windows(self, n: int, seed: int = 12345) -> Batch:
        """``n`` windows drawn once from ``seed`` (for a fixed evaluation batch)."""
        return self.sample(np.random.default_rng(seed), n)


def bank_summary(bank: SceneBank) -> dict[str, object]:
    return {
        "num_scenes": bank.num_scenes,
        "frames_per_scene": bank.frames_per_scene,
        "windows_per_scene": bank.windows_per_scene(),
        "memory_mib": round(bank.nbytes / 2**20, 2),
        "seeds_first": bank.seeds[:3],
    }
