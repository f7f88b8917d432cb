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

Run: ``PYTHONPATH=server python -m disk.training.train --minutes 45 --out server/disk/weights/tiny.safetensors``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..models.checkpoint import save_checkpoint
from ..models.codec import ConvCodec
from ..models.neural import NeuralWorldModel, build_neural_model
from .data import Batch, SceneBank, bank_summary, training_seeds
from .objective import (
    EMA,
    compute_loss,
    fixed_batch_loss,
    set_train,
    trainable_parameters,
    zero_init_outputs,
)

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


# -- schedule -----------------------------------------------------------------------------------
def lr_at(cfg: TrainConfig, step: int, progress: float) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = min(1.0, max(0.0, progress))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


# -- outputs --------------------------------------------------------------------------------------
def side_paths(out: Path) -> dict[str, Path]:
    stem = out.with_suffix("")
    return {"json": Path(f"{stem}.train.json"), "png": Path(f"{stem}.loss.png")}


def write_outputs(out: Path, model: NeuralWorldModel, record: dict, plot: bool = True) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    save_checkpoint(model, tmp)
    os.replace(tmp, out)
    paths = side_paths(out)
    tmpj = paths["json"].with_name(paths["json"].name + ".tmp")
    tmpj.write_text(json.dumps(record, indent=1, default=float))
    os.replace(tmpj, paths["json"])
    if plot:
        try:
            plot_losses(record, paths["png"])
        except Exception as e:  # a plot must never lose a checkpoint
            print(f"loss plot failed: {e}", file=sys.stderr)


def plot_losses(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hist = record.get("history", [])
    val = record.get("val_history", [])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    if hist:
        s = [h["step"] for h in hist]
        ax[0].plot(s, [h["vis"] for h in hist], label="vis (train)")
        ax[0].plot(s, [h["traj"] for h in hist], label="traj (train)")
    if val:
        s = [h["step"] for h in val]
        ax[0].plot(s, [h["vis"] for h in val], "o-", ms=3, label="vis (val, EMA)")
        ax[0].plot(s, [h["traj"] for h in val], "o-", ms=3, label="traj (val, EMA)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("MSE (velocity, or data for data heads)")
    ax[0].legend(fontsize=7)
    ax[0].set_title("losses")
    if hist:
        ax[1].plot([h["step"] for h in hist], [h["lr"] for h in hist])
    ax[1].set_xlabel("step")
    ax[1].set_title("learning rate")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# -- the loop -------------------------------------------------------------------------------------
def _state_path(cfg: TrainConfig, out: Path) -> Path:
    d = Path(cfg.state_dir) if cfg.state_dir else out.parent
    return d / f"{out.stem}.state.pt"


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


def _new_accumulator() -> dict:
    """Zeroed sums of the losses (and chain-of-forward samples) between two logged history points."""
    return {"loss": 0.0, "vis": 0.0, "traj": 0.0, "n": 0, "cof": 0}


@dataclass
class _Run:
    """What the sections of one :func:`train` run share: the set-up, the RNGs, the counters and the
    histories (those that go into the resumable state)."""

    cfg: TrainConfig
    out: Path
    log: Callable[..., None]
    t_start: float
    model: NeuralWorldModel
    bank: SceneBank
    render_s: float
    val_batch: Batch
    params: list
    opt: torch.optim.Optimizer
    ema: EMA | None
    gen: torch.Generator
    rng: np.random.Generator
    history: list[dict] = field(default_factory=list)
    val_history: list[dict] = field(default_factory=list)
    segments: list[dict] = field(default_factory=list)
    step_times: list[float] = field(default_factory=list)
    step: int = 0
    used_s: float = 0.0  # training-loop seconds of earlier segments (a resumed run)
    t_loop: float = 0.0
    last_ckpt: float = 0.0
    acc: dict = field(default_factory=_new_accumulator)
    running: float | None = None

    @property
    def state_path(self) -> Path:
        return _state_path(self.cfg, self.out)

    @property
    def budget_s(self) -> float | None:
        return self.cfg.minutes * 60.0 if self.cfg.minutes else None

    def save_model(self) -> NeuralWorldModel:
        """The weights that are saved and validated: the EMA's, or the raw ones without an EMA."""
        return self.ema.model if self.ema is not None else self.model

    def loop_s(self) -> float:
        return self.used_s + time.perf_counter() - self.t_loop

    def progress(self) -> float:
        p = self.step / max(1, self.cfg.steps)
        if self.budget_s:
            p = max(p, self.loop_s() / self.budget_s)
        return p

    def validate(self, step: int) -> dict:
        """The validation losses of the saved weights on the fixed held-out batch, appended to the
        history at ``step``."""
        v = fixed_batch_loss(self.save_model(), self.val_batch, traj_weight=self.cfg.traj_weight)
        self.val_history.append({"step": step, **v})
        return v

    def record(self, done: bool, evaluation: dict | None = None) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "model_config": self.model.config.to_dict(),
            "data": bank_summary(self.bank),
            "steps_done": self.step,
            "finished": done,
            "render_s": round(self.render_s, 2),
            "train_s": round(self.loop_s(), 2),
            "total_s": round(time.perf_counter() - self.t_start + self.used_s, 2),
            "segments": self.segments,
            "mean_step_s": float(np.mean(self.step_times[-200:])) if self.step_times else None,
            "saved_weights": "ema" if self.ema is not None else "raw",
            "history": self.history,
            "val_history": self.val_history,
            "evaluation": evaluation,
        }


def _save_state(run: _Run) -> None:
    """Writes the resumable state (weights, EMA, optimizer, RNGs, histories) into the state directory."""
    if not run.cfg.state_dir:
        return
    state_path = run.state_path
    state_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = state_path.with_name(state_path.name + ".tmp")
    nets = ("mst", "traj", "vis")
    torch.save(
        {
            "model": {n: getattr(run.model, n).state_dict() for n in nets},
            "ema": {n: getattr(run.ema.model, n).state_dict() for n in nets} if run.ema is not None else None,
            "opt": run.opt.state_dict(),
            "rng": run.rng.bit_generator.state,
            "gen": run.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "step": run.step,
            "used_s": run.loop_s(),
            "history": run.history,
            "val_history": run.val_history,
            "segments": run.segments,
            "config": run.cfg.to_dict(),
        },
        tmp,
    )
    os.replace(tmp, state_path)


def _resume(run: _Run) -> None:
    """With ``resume``, loads the saved state (weights, EMA, optimizer, RNGs, counters, histories)."""
    cfg, state_path = run.cfg, run.state_path
    if cfg.resume and state_path.exists():
        st = torch.load(state_path, weights_only=False)
        for name, net in (("mst", run.model.mst), ("traj", run.model.traj), ("vis", run.model.vis)):
            net.load_state_dict(st["model"][name])
            if run.ema is not None:
                getattr(run.ema.model, name).load_state_dict(st["ema"][name])
        run.opt.load_state_dict(st["opt"])
        run.rng.bit_generator.state = st["rng"]
        run.gen.set_state(st["gen"])
        torch.set_rng_state(st["torch_rng"])
        run.step, run.used_s = int(st["step"]), float(st["used_s"])
        run.history, run.val_history, run.segments = st["history"], st["val_history"], st.get("segments", [])
        run.log(f"resumed from {state_path} at step {run.step} ({run.used_s / 60:.1f} min of training used)")
    elif cfg.resume:
        run.log(f"no state at {state_path}: starting afresh")


def _progress_bar(run: _Run):
    """The tqdm bar of the loop (``None`` without ``progress``; tqdm turns it off off a terminal)."""
    if not run.cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=run.cfg.steps if run.budget_s is None else None,
        initial=run.step,
        desc="train",
        file=sys.stderr,
        disable=None,
        unit="step",
        dynamic_ncols=True,
        mininterval=10.0,
    )  # off when not a terminal


def _train_step(run: _Run) -> tuple[float, dict[str, float], torch.Tensor | None]:
    """One optimizer step (learning rate, batch, chain-of-forward mask, loss, EMA); returns the
    learning rate, the losses and the mask."""
    cfg = run.cfg
    t0 = time.perf_counter()
    p = run.progress()
    lr = lr_at(cfg, run.step, p)
    for g in run.opt.param_groups:
        g["lr"] = lr
    batch = run.bank.sample(run.rng, cfg.batch_size)
    cof_mask = None
    if cfg.cof_prob > 0 and p >= cfg.cof_start:
        cof_mask = torch.from_numpy(run.rng.random(cfg.batch_size) < cfg.cof_prob)
    losses = compute_loss(
        run.model, batch, run.gen, cfg.traj_weight, cof_mask, cfg.t_logit_std, cfg.draws, cfg.vis_draws, cfg.cof_poses
    )
    run.opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(run.params, cfg.grad_clip)
    run.opt.step()
    if run.ema is not None:
        run.ema.update(run.model, run.step)
    run.step += 1
    run.step_times.append(time.perf_counter() - t0)
    return lr, {k: float(v.detach()) for k, v in losses.items()}, cof_mask


def _log_step(run: _Run, lr: float, lv: dict[str, float], cof_mask: torch.Tensor | None, bar) -> None:
    """The bookkeeping after a step: the running loss, the logged means, the validation and the bar."""
    cfg, step, acc = run.cfg, run.step, run.acc
    run.running = lv["loss"] if run.running is None else 0.98 * run.running + 0.02 * lv["loss"]
    for k in ("loss", "vis", "traj"):
        acc[k] += lv[k]
    acc["n"] += 1
    acc["cof"] += int(cof_mask.sum()) if cof_mask is not None else 0
    if step % cfg.log_every == 0 or step == cfg.steps:
        n = acc["n"]
        run.history.append(
            {
                "step": step,
                "loss": acc["loss"] / n,
                "vis": acc["vis"] / n,
                "traj": acc["traj"] / n,
                "lr": lr,
                "cof_frac": acc["cof"] / (n * cfg.batch_size),
                "time_s": round(run.loop_s(), 2),
            }
        )
        run.acc = _new_accumulator()
    if cfg.val_every and step % cfg.val_every == 0:
        v = run.validate(step)
        run.log(
            f"step {step}: validation {json.dumps({k: round(x, 5) for k, x in v.items()})} "
            f"({run.loop_s() / 60:.1f} min)"
        )
    if bar is not None:
        bar.update(1)
        bar.set_postfix(
            loss=f"{run.running:.4f}",
            vis=f"{lv['vis']:.4f}",
            traj=f"{lv['traj']:.4f}",
            lr=f"{lr:.1e}",
            refresh=False,
        )


def _maybe_checkpoint(run: _Run) -> None:
    """Every ``checkpoint_every`` steps or ``checkpoint_minutes``: the outputs and the resumable state."""
    cfg = run.cfg
    now = time.perf_counter()
    if (cfg.checkpoint_every and run.step % cfg.checkpoint_every == 0) or (
        cfg.checkpoint_minutes and now - run.last_ckpt > 60.0 * cfg.checkpoint_minutes
    ):
        write_outputs(run.out, run.save_model(), run.record(False))
        _save_state(run)
        run.last_ckpt = now


def _loop(run: _Run) -> None:
    """The training loop, up to ``steps`` (or this segment's end) or the time budget."""
    cfg = run.cfg
    bar = _progress_bar(run)
    if not run.val_history:
        run.validate(0)
    try:
        stop_at = cfg.steps if cfg.segment_steps is None else min(cfg.steps, run.step + cfg.segment_steps)
        while run.step < stop_at and (run.budget_s is None or run.loop_s() < run.budget_s):
            lr, lv, cof_mask = _train_step(run)
            _log_step(run, lr, lv, cof_mask, bar)
            _maybe_checkpoint(run)
    finally:
        if bar is not None:
            bar.close()


def _finish(run: _Run) -> None:
    """The last state, validation and outputs; for a finished run, the one-step sampled evaluation."""
    cfg = run.cfg
    _save_state(run)
    if not run.val_history or run.val_history[-1]["step"] != run.step:
        run.validate(run.step)
    finished = run.step >= cfg.steps or bool(run.budget_s and run.loop_s() >= run.budget_s)
    write_outputs(run.out, run.save_model(), run.record(finished))
    if finished and cfg.eval_at_end and cfg.eval_scenes > 0:
        from .evaluate import evaluate_one_step

        t0 = time.perf_counter()
        seeds = training_seeds("val", cfg.eval_scenes, offset=cfg.val_scenes)
        evaluation = evaluate_one_step(
            run.save_model(), seeds, indices=(30, 60), diffusion_steps=cfg.eval_steps, seed=cfg.seed
        )
        evaluation["eval_s"] = round(time.perf_counter() - t0, 2)
        run.log(
            "evaluation: " + json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in evaluation.items()})
        )
        write_outputs(run.out, run.save_model(), run.record(True, evaluation))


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
