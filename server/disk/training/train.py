"""Joint training of the tiny Epona-style world model (MST + TrajDiT + VisDiT), on the CPU.

Objective (rectified flow, Epona's convention ``x_t = t * data + (1 - t) * noise``, the networks
predict ``data - noise``, ``t = 0`` noise, ``t = 1`` data)::

    loss = MSE(VisDiT velocity) + traj_weight * MSE(TrajDiT velocity)

- both branches read the MST output of the 10-frame context (latents + delta poses), and the MST
  is trained end-to-end by both losses;
- TrajDiT's data: the 15 future poses, normalised with :func:`disk.models.poses.normalize_poses`;
- VisDiT's data: the next frame's latent; its pose condition is the normalised ground-truth first
  future pose (teacher forcing);
- training times: ``u ~ logit-normal(0, 1)`` pushed through the sampler's Flux shift,
  ``t = 1 - shift_mu(u)`` with ``mu`` from the branch's token count (the same shift as
  :func:`disk.models.schedule.time_grid`, so training emphasises the noisy end where the
  sampler spends its steps);
- **chain of forward** (Epona): after ``cof_start`` of the run, each sample with probability
  ``cof_prob`` has its last context frame replaced by the model's own one-step estimate of it,
  made without gradient from the context one frame earlier (``x_hat = x_t + (1 - t) v`` at a random
  ``t``), and that frame's delta pose by the model's own (one-step) first predicted pose;
- AdamW, linear warm-up then cosine decay of the learning rate over the run's progress (the larger
  of steps done / ``steps`` and time used / ``minutes``), gradient clipping, an EMA of the weights
  (saved as the checkpoint), periodic checkpoints, a fixed held-out batch for a low-variance
  validation loss, and a one-step sampled evaluation at the end.

With ``minutes`` unset the run is bit-for-bit reproducible from ``seed`` (the time budget makes the
schedule, and hence the result, depend on the machine's speed).

The schedule, the outputs and the stages of the loop are :mod:`disk.training.run`'s.

Run: ``PYTHONPATH=server python -m disk.training.train --minutes 45 --out server/disk/weights/tiny.safetensors``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..models.codec import ConvCodec
from ..models.neural import NeuralWorldModel, build_neural_model
from .data import SceneBank, training_seeds
from .objective import EMA, set_train, trainable_parameters, zero_init_outputs
from .run import _finish, _loop, _resume, _Run

VAL_FRAMES = 32  # frames per held-out scene of the fixed validation batch
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "weights" / "tiny.safetensors"


@dataclass
class TrainConfig:
    model: str = "tiny"
    out: str = str(DEFAULT_OUT)
    # the trained frame codec (disk.training.codec) embedded, frozen, in a model with a conv codec
    codec: str | None = None
    # start from the weights (codec included) and config of this checkpoint instead of a fresh
    # model: a fine-tune (``model``, ``codec`` and ``init_seed`` are then not used)
    init: str | None = None
    # noise draws (times, noises) per context window for TrajDiT and VisDiT: the MST runs once per
    # window, and TrajDiT is cheap
    draws: int = 1
    vis_draws: int = 1
    # where the resumable state goes (weights, EMA, optimizer, RNGs, history) and the latent cache
    state_dir: str | None = None
    resume: bool = False
    # stop this run after so many steps (the schedule still spans ``steps`` / ``minutes``): a run
    # in parts, continued with ``resume``
    segment_steps: int | None = None
    seed: int = 0
    init_seed: int = 0
    # data
    num_scenes: int = 160
    frames_per_scene: int = 80
    val_scenes: int = 8
    workers: int | None = None
    # optimisation
    steps: int = 100_000
    minutes: float | None = None
    batch_size: int = 8
    lr: float = 5e-4
    min_lr_ratio: float = 0.05
    warmup_steps: int = 150
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.99)
    grad_clip: float = 1.0
    traj_weight: float = 1.0
    zero_init_out: bool = True
    ema_decay: float = 0.999
    # chain of forward
    cof_prob: float = 0.4
    cof_start: float = 0.2
    # chain of forward replaces the last delta pose too (Epona); off: only the last latent, the
    # poses stay the true ones (the constant-velocity prior of TrajDiT reads them)
    cof_poses: bool = True
    # time sampling
    t_logit_std: float = 1.0
    # logging / checkpoints / evaluation
    threads: int = 2
    log_every: int = 25
    val_every: int = 250
    val_windows: int = 16
    checkpoint_every: int = 1000
    checkpoint_minutes: float = 5.0
    eval_at_end: bool = True
    eval_scenes: int = 6
    eval_steps: int = 20
    progress: bool = True

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d


# -- the set-up -----------------------------------------------------------------------------------
def _bank_cache_path(cfg: TrainConfig, out: Path, split: str) -> Path | None:
    if not cfg.state_dir:
        return None
    return Path(cfg.state_dir) / (
        f"bank-{split}-{cfg.num_scenes if split == 'train' else cfg.val_scenes}"
        f"x{cfg.frames_per_scene if split == 'train' else VAL_FRAMES}-s{cfg.seed}.pt"
    )


def embed_codec(model: NeuralWorldModel, path: str) -> None:
    """Loads the trained codec at ``path`` into ``model`` (which must have a conv codec of the same
    sizes)."""
    from .codec import codec_meta, load_codec

    if not isinstance(model.codec, ConvCodec):
        raise ValueError(f"--codec given, but model {model.config.name!r} has a {model.config.codec!r} codec")
    trained = load_codec(path)
    if codec_meta(trained) != codec_meta(model.codec):
        raise ValueError(
            f"codec {path!r} has sizes {codec_meta(trained)}, the model's config wants {codec_meta(model.codec)}"
        )
    model.codec.net.load_state_dict(trained.net.state_dict())


def _banks(cfg: TrainConfig, out: Path, bank, val_bank, log):
    """The training and validation banks (rendered, or read from the state directory's cache)."""

    def get(split, n, frames, offset_seed, given):
        if given is not None or n <= 0:
            return given
        cache = _bank_cache_path(cfg, out, split)
        if cache is not None and cache.exists():
            b = SceneBank.load(cache)
            log(f"data: {split} bank read from {cache}")
            return b
        b = SceneBank(
            training_seeds(split, n),
            frames,
            workers=cfg.workers,
            offset_seed=offset_seed,
            progress=cfg.progress and split == "train",
        )
        if cache is not None:
            b.save(cache)
        return b

    bank = get("train", cfg.num_scenes, cfg.frames_per_scene, cfg.seed, bank)
    val_bank = get("val", cfg.val_scenes, VAL_FRAMES, cfg.seed + 1, val_bank)
    return bank, val_bank


def _model(cfg: TrainConfig, log: Callable[..., None]) -> NeuralWorldModel:
    """The model to train: the checkpoint of ``init`` or a fresh one, with the trained codec embedded."""
    if cfg.init:
        from ..models.checkpoint import load_checkpoint

        model = load_checkpoint(cfg.init)
        log(f"init: weights and config of {cfg.init} ({model.config.name!r})")
    else:
        model = build_neural_model(cfg.model, "cpu", cfg.init_seed)
    if cfg.codec:
        embed_codec(model, cfg.codec)
    return model


def _encode_banks(cfg: TrainConfig, out: Path, model: NeuralWorldModel, bank, val_bank, log) -> None:
    """Encodes every frame of the banks once (the codec is frozen), caching them in the state directory."""
    if not isinstance(model.codec, ConvCodec):
        return
    for b in (bank, val_bank):
        if b is not None and b.latents is None:
            t0 = time.perf_counter()
            b.attach_latents(model.codec)
            log(f"data: {b.num_scenes} scenes encoded in {time.perf_counter() - t0:.1f} s")
            cache = _bank_cache_path(cfg, out, "train" if b is bank else "val")
            if cache is not None:
                b.save(cache)


def _optimizer(cfg: TrainConfig, model: NeuralWorldModel) -> tuple[list, torch.optim.Optimizer, EMA | None]:
    """The trained parameters, their AdamW (no weight decay on vectors) and the EMA of the weights."""
    if cfg.zero_init_out and not cfg.init:
        zero_init_outputs(model)
    set_train(model, True)
    params = trainable_parameters(model)
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
        betas=tuple(cfg.betas),
    )
    ema = EMA(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    return params, opt, ema


def train(config: TrainConfig, bank: SceneBank | None = None, val_bank: SceneBank | None = None) -> Path:
    """Train and save; returns the checkpoint path (EMA weights if ``ema_decay`` > 0)."""
    cfg = config
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, int(cfg.threads)))
    out = Path(cfg.out)
    log = (lambda *a: print(*a, flush=True)) if cfg.progress else (lambda *a: None)

    model = _model(cfg, log)
    bank, val_bank = _banks(cfg, out, bank, val_bank, log)
    _encode_banks(cfg, out, model, bank, val_bank, log)
    render_s = time.perf_counter() - t_start
    log(f"data: {bank.memory_report()} (ready in {render_s:.1f} s)")
    val_batch = (val_bank or bank).fixed_windows(cfg.val_windows, seed=cfg.seed + 99)
    params, opt, ema = _optimizer(cfg, model)

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    run = _Run(cfg, out, log, t_start, model, bank, render_s, val_batch, params, opt, ema, gen, rng)
    _resume(run)
    run.t_loop = run.last_ckpt = time.perf_counter()
    run.segments.append(
        {
            "start_step": run.step,
            "threads": int(cfg.threads),
            "minutes": cfg.minutes,
            "start_loop_s": round(run.used_s, 1),
        }
    )
    _loop(run)
    _finish(run)
    log(f"saved {out} after {run.step} steps ({time.perf_counter() - t_start:.0f} s)")
    return out


# -- command line ---------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(prog="disk train", description="Train the tiny neural world model on the CPU.")
    p.add_argument("--out", default=d.out, help=f"checkpoint path (default {d.out})")
    p.add_argument("--codec", default=d.codec, help="trained frame codec (python -m disk.training.codec) to embed")
    p.add_argument("--draws", type=int, default=d.draws, help="TrajDiT noise draws per context window")
    p.add_argument("--vis-draws", type=int, default=d.vis_draws, help="VisDiT noise draws per context window")
    p.add_argument("--state-dir", default=d.state_dir, help="directory of the resumable state and data cache")
    p.add_argument("--resume", action="store_true", help="continue from the state in --state-dir")
    p.add_argument("--segment-steps", type=int, default=None, help="stop this run after N steps (resume later)")
    p.add_argument("--val-windows", type=int, default=d.val_windows)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--minutes", type=float, default=d.minutes, help="wall-clock budget of the training loop")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=float, default=d.grad_clip)
    p.add_argument("--traj-weight", type=float, default=d.traj_weight)
    p.add_argument("--ema-decay", type=float, default=d.ema_decay)
    p.add_argument("--cof-prob", type=float, default=d.cof_prob)
    p.add_argument("--cof-start", type=float, default=d.cof_start)
    p.add_argument(
        "--no-cof-poses",
        action="store_true",
        help="chain of forward replaces only the last latent, not the last delta pose",
    )
    p.add_argument("--init", default=d.init, help="fine-tune: start from this checkpoint's weights and config")
    p.add_argument("--num-scenes", type=int, default=d.num_scenes)
    p.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene)
    p.add_argument("--val-scenes", type=int, default=d.val_scenes)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--init-seed", type=int, default=d.init_seed)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes)
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--eval-scenes", type=int, default=d.eval_scenes)
    p.add_argument("--eval-steps", type=int, default=d.eval_steps)
    p.add_argument("--no-eval", action="store_true")
    p.add_argument("--no-zero-init", action="store_true")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    cfg = TrainConfig(
        codec=a.codec,
        init=a.init,
        cof_poses=not a.no_cof_poses,
        draws=a.draws,
        vis_draws=a.vis_draws,
        segment_steps=a.segment_steps,
        state_dir=a.state_dir,
        resume=a.resume,
        val_windows=a.val_windows,
        log_every=a.log_every,
        out=a.out,
        steps=a.steps,
        minutes=a.minutes,
        batch_size=a.batch_size,
        lr=a.lr,
        warmup_steps=a.warmup_steps,
        weight_decay=a.weight_decay,
        grad_clip=a.grad_clip,
        traj_weight=a.traj_weight,
        ema_decay=a.ema_decay,
        cof_prob=a.cof_prob,
        cof_start=a.cof_start,
        num_scenes=a.num_scenes,
        frames_per_scene=a.frames_per_scene,
        val_scenes=a.val_scenes,
        workers=a.workers,
        seed=a.seed,
        init_seed=a.init_seed,
        threads=a.threads,
        checkpoint_every=a.checkpoint_every,
        checkpoint_minutes=a.checkpoint_minutes,
        val_every=a.val_every,
        eval_scenes=a.eval_scenes,
        eval_steps=a.eval_steps,
        eval_at_end=not a.no_eval,
        zero_init_out=not a.no_zero_init,
        progress=not a.quiet,
    )
    train(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
