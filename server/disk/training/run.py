"""One run of :func:`disk.training.train.train`: the learning-rate schedule, the outputs a run writes
(checkpoint, record, loss plot), the state its stages share (:class:`_Run`), its resumable state, and
the stages themselves: a step, its bookkeeping, the checkpoints, the loop and the finish."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..models.checkpoint import save_checkpoint
from ..models.neural import NeuralWorldModel
from .data import Batch, SceneBank, bank_summary, training_seeds
from .objective import EMA, compute_loss, fixed_batch_loss

if TYPE_CHECKING:
    from .train import TrainConfig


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


# -- the run --------------------------------------------------------------------------------------
def _state_path(cfg: TrainConfig, out: Path) -> Path:
    d = Path(cfg.state_dir) if cfg.state_dir else out.parent
    return d / f"{out.stem}.state.pt"


def _new_accumulator() -> dict:
    """Zeroed sums of the losses (and chain-of-forward samples) between two logged history points."""
    return {"loss": 0.0, "vis": 0.0, "traj": 0.0, "n": 0, "cof": 0}


@dataclass
class _Run:
    """What the sections of one :func:`disk.training.train.train` run share: the set-up, the RNGs, the
    counters and the histories (those that go into the resumable state)."""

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
