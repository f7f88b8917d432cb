"""TrajDiT fine-tuned alone, on the frozen MST features of a checkpoint (``disk train-traj``).

The joint training (:mod:`disk.training.train`) spends most of its time in the MST and VisDiT, so
TrajDiT sees few samples. Here the MST, VisDiT and codec of ``init`` stay as they are: the MST
tokens and the constant-velocity prior of every training window are computed once (and cached),
and TrajDiT is trained on them with large batches, under the same objective as the joint training
(:func:`disk.training.objective.traj_loss`), with an EMA of its weights.

Selection: every ``eval_every`` steps the EMA is sampled (the engine's own trajectory velocity and
Euler sampler, ``diffusion_steps`` steps) on held-out windows of ``select_scenes`` validation
scenes that start ``select_offset`` seeds into the validation split, so they are disjoint from the
scenes ``disk eval`` reports on (the first validation seeds). The score is the mean, over the 1, 2
and 3 s horizons, of the open-loop L2 divided by constant velocity's; the best EMA (the initial
weights included) is written into a copy of ``init``. Nothing else of the checkpoint changes.

``--traj-motion N`` first extends TrajDiT to read the latest N context motions unquantised
(:func:`with_motion`, computing what it did until trained). ``--motion-noise m`` adds Gaussian noise
of ``m`` times init's own sampled first-pose error (measured on the selection windows) to every
context motion, in training and in the selection: in a closed loop the motions are the model's own.
With ``--noise-uniform`` each training window's noise is scaled by a factor drawn from [0, 1], and the
selection scores clean and noisy motions alike.

Resumable (``--resume``): the state (weights, EMA, optimizer, RNGs, log, best) is saved every
``checkpoint_minutes`` in ``state_dir``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..evaluation.metrics import l2_at_horizons
from ..evaluation.plan import val_seeds
from ..evaluation.running import constant_velocity
from ..models.checkpoint import load_checkpoint, save_checkpoint
from ..models.neural import NeuralWorldModel, build_neural_model, motion_cond
from ..models.poses import denormalize_poses, normalize_poses
from ..models.schedule import time_grid
from ..models.trajdit import TrajDiT
from ..orchestration.sampler import euler_sample
from .data import SceneBank, training_seeds
from .objective import ema_update, encode_frames, flow_pair, sample_t, traj_loss


def _f(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrajFinetuneConfig:
    """The settings of ``disk train-traj`` (each field is a flag of the same name)."""

    init: str = _f("", "the checkpoint whose TrajDiT is fine-tuned (its MST, VisDiT and codec are kept)")
    out: str = _f("", "where the fine-tuned checkpoint goes")
    state_dir: str = _f("", "resumable state and the feature cache (default: the directory of --out)")
    resume: bool = _f(False, "continue the run saved in --state-dir")
    bank: str = _f("", "a saved training bank (disk train's bank-train-*.pt) instead of rendering one")
    num_scenes: int = _f(120, "training scenes rendered when no --bank is given")
    frames_per_scene: int = _f(60, "frames per rendered training scene")
    seed: int = _f(0, "the bank's frame offsets, the noise and the batches")
    minutes: float = _f(50.0, "the training loop's time budget")
    steps: int = _f(1_000_000, "the most optimizer steps")
    batch_size: int = _f(128, "windows per step (one noise draw each)")
    lr: float = _f(2e-4, "AdamW learning rate (constant after warm-up)")
    warmup_steps: int = _f(50, "linear learning-rate warm-up")
    weight_decay: float = _f(0.0, "AdamW weight decay")
    grad_clip: float = _f(1.0, "gradient norm clip")
    ema_decay: float = _f(0.998, "EMA of TrajDiT's weights (what is evaluated and shipped)")
    eval_every: int = _f(300, "steps between selection evaluations")
    select_scenes: int = _f(24, "held-out validation scenes of the selection")
    select_offset: int = _f(100, "how many validation seeds the selection skips (those disk eval reports on)")
    select_windows: int = _f(6, "windows per selection scene")
    select_draws: int = _f(2, "noise draws per selection window")
    diffusion_steps: int = _f(100, "sampler steps of the selection")
    traj_motion: int = _f(
        0, "extend TrajDiT to read the latest N unquantised motions (ModelConfig.traj_motion; 0: as init has it)"
    )
    motion_noise: float = _f(
        0.0,
        "Gaussian noise added to every context motion in training (prior and motion features recomputed), "
        "its std this multiple of init's sampled first-pose error on the selection windows (per x, y, yaw): "
        "in closed loop the motions are the model's own",
    )
    noise_uniform: bool = _f(
        False,
        "with --motion-noise: each training window's noise scaled by a factor drawn uniformly from [0, 1] "
        "(so TrajDiT may tell a clean history from a noisy one by its jitter), and the selection's score the "
        "mean of its scores on the clean and on the noisy motions (open loop the motions are the world's, "
        "in closed loop the model's own)",
    )
    threads: int = _f(2, "torch threads")
    checkpoint_minutes: float = _f(5.0, "minutes between saved states")
    progress: bool = _f(True, "print progress")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# -- features -------------------------------------------------------------------------------------
TRAJ_COND = ("ctx", "prior", "motion")  # the conditioning TrajDiT reads (motion with traj_motion)


@torch.no_grad()
def features(model: NeuralWorldModel, latents: torch.Tensor, poses: torch.Tensor, chunk: int = 64) -> dict:
    """TrajDiT's conditioning of context windows (``[n, T, tokens, C]`` latents, ``[n, T, 3]`` delta
    poses): the MST tokens, the constant-velocity prior and, with ``traj_motion``, the motions."""
    parts: dict[str, list[torch.Tensor]] = {}
    for a in range(0, len(latents), chunk):
        cond = model.condition(latents[a : a + chunk].float(), poses[a : a + chunk].float())
        for k in TRAJ_COND:
            if k in cond:
                parts.setdefault(k, []).append(cond[k].float())
    return {k: torch.cat(v) for k, v in parts.items()}


def with_motion(model: NeuralWorldModel, n: int) -> NeuralWorldModel:
    """``model`` with a TrajDiT that also reads the latest ``n`` motions (``traj_motion``): every
    weight carried over, the new input's last layer zero, so it computes what ``model`` does
    (``n = 0``: ``model`` as it is, whatever it reads)."""
    if n in (0, model.config.traj_motion):
        return model
    if model.config.traj_motion:
        raise ValueError(f"the checkpoint's TrajDiT already reads {model.config.traj_motion} motions")
    new = build_neural_model(dataclasses.replace(model.config, traj_motion=n), "cpu", 0)
    for name, net in model.networks().items():
        target = new.networks()[name]
        missing, unexpected = target.load_state_dict(net.state_dict(), strict=name != "traj")
        if unexpected or any(not k.startswith("motion_in.") for k in missing):
            raise ValueError(f"traj: cannot extend ({missing=}, {unexpected=})")
        target.requires_grad_(False)
    return new


def bank_features(model: NeuralWorldModel, bank: SceneBank) -> dict[str, torch.Tensor]:
    """Every window of ``bank``: ``ctx``, ``prior`` and the normalised future poses ``data``."""
    if bank.latents is None:
        bank.attach_latents(model.codec)
    t = model.context_frames
    idx = np.arange(bank.first_index, bank.last_index + 1)
    scenes = np.repeat(np.arange(bank.num_scenes), len(idx))
    frames = np.tile(idx, bank.num_scenes)
    parts: dict[str, list[torch.Tensor]] = {}
    for a in range(0, len(scenes), 256):
        b = bank.window(scenes[a : a + 256], frames[a : a + 256])
        assert b.latents is not None  # attached above
        f = features(model, b.latents[:, -t:], b.poses[:, -t:])
        f["data"] = normalize_poses(b.future.float())
        f["motions"] = b.poses[:, -t:].float()  # raw, for the motion noise
        for k, v in f.items():
            parts.setdefault(k, []).append(v)
    return {k: torch.cat(v) for k, v in parts.items()}


def selection_features(model: NeuralWorldModel, cfg: TrajFinetuneConfig) -> dict[str, torch.Tensor]:
    """The held-out selection windows: ``ctx``, ``prior``, the true future poses ``truth`` and
    constant velocity's ``cv`` (physical units, float64)."""
    from ..world import Scene, stacked_context

    t, h = model.context_frames, model.traj_len
    scenes = [Scene(s, image_size=model.codec.image_size) for s in val_seeds(cfg.select_scenes, cfg.select_offset)]
    last = scenes[0].num_frames - h - 2
    idx = [int(v) for v in np.linspace(t - 1, last, cfg.select_windows)]
    win = [(sc, i) for sc in scenes for i in idx]
    frames, poses = stacked_context([sc for sc, _ in win], [i for _, i in win], t)
    truth = np.stack([sc.future_poses(i, horizon=h) for sc, i in win]).astype(np.float64)
    with torch.no_grad():
        lat = encode_frames(model, torch.from_numpy(frames))
    return {
        **features(model, lat, torch.from_numpy(poses)),
        "motions": torch.from_numpy(poses).float(),
        "truth": torch.from_numpy(truth),
        "cv": torch.from_numpy(constant_velocity(poses[:, -1], h)),
    }


# -- selection ------------------------------------------------------------------------------------
def sample_poses(model: NeuralWorldModel, sel: dict[str, torch.Tensor], steps: int, seed: int) -> torch.Tensor:
    """The selection windows' future poses (physical) sampled from noise of ``seed``, through the
    engine's trajectory velocity and Euler sampler."""
    cond = {k: sel[k] for k in TRAJ_COND if k in sel}
    x = torch.randn(len(sel["truth"]), model.traj_len, 3, generator=torch.Generator().manual_seed(seed))
    grid = time_grid(steps, model.traj_len)
    return denormalize_poses(euler_sample(lambda x, t: model.trajectory_velocity(x, t, cond), x, grid))


def open_loop_ratios(model: NeuralWorldModel, sel: dict[str, torch.Tensor], steps: int, draws: int) -> dict:
    """Sampled open-loop L2 over constant velocity's at each horizon (means over windows, then
    over ``draws`` noise draws)."""
    truth = sel["truth"].numpy()
    cv = {k: float(v.mean()) for k, v in l2_at_horizons(sel["cv"].numpy(), truth).items()}
    ratios: dict[str, list[float]] = {k: [] for k in cv}
    for d in range(draws):
        poses = sample_poses(model, sel, steps, 1000 + d)
        for k, v in l2_at_horizons(poses.double().numpy(), truth).items():
            ratios[k].append(float(v.mean()) / cv[k])
    out = {k: float(np.mean(v)) for k, v in ratios.items()}
    out["score"] = float(np.mean(list(out.values())))
    return out


def first_pose_error(model: NeuralWorldModel, sel: dict[str, torch.Tensor], steps: int) -> torch.Tensor:
    """The std (x, y, yaw) of the sampled first pose's error on the selection windows: the error
    of the motion the model hands its next rollout step. (On a copy of TrajDiT: what it caches
    under inference mode must not reach the training.)"""
    keep = model.traj
    model.traj = copy.deepcopy(keep)
    try:
        poses = sample_poses(model, sel, steps, 999)
    finally:
        model.traj = keep
    return (poses[:, 0].double() - sel["truth"][:, 0]).std(0).float()


def noisy_motion_cond(
    model: NeuralWorldModel, motions: torch.Tensor, std: torch.Tensor, gen: torch.Generator, uniform: bool = False
) -> dict[str, torch.Tensor]:
    """TrajDiT's motion conditioning (:func:`motion_cond`) of ``motions [n, T, 3]`` with Gaussian
    noise of ``std`` (x, y, yaw) on every motion; ``uniform``: each window's noise scaled by a
    factor drawn from [0, 1]."""
    noise = std * torch.randn(motions.shape, generator=gen)
    if uniform:
        noise = noise * torch.rand(len(motions), 1, 1, generator=gen)
    return motion_cond(model.config, motions + noise)


# -- the run --------------------------------------------------------------------------------------
def _cache_key(cfg: TrajFinetuneConfig) -> str:
    h = hashlib.sha256()
    with open(cfg.init, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    spec = [cfg.bank or f"{cfg.num_scenes}x{cfg.frames_per_scene}-s{cfg.seed}", cfg.select_scenes, cfg.select_offset]
    spec += [cfg.select_windows, cfg.traj_motion, "motions"]
    h.update(json.dumps(spec).encode())
    return h.hexdigest()[:16]


def _load_features(model: NeuralWorldModel, cfg: TrajFinetuneConfig, state_dir: Path, log) -> tuple[dict, dict]:
    path = state_dir / f"traj-features-{_cache_key(cfg)}.pt"
    if path.exists():
        d = torch.load(path, weights_only=True)
        log(f"features read from {path}")
        return d["train"], d["select"]
    t0 = time.perf_counter()
    if cfg.bank:
        bank = SceneBank.load(cfg.bank)
    else:
        bank = SceneBank(training_seeds("train", cfg.num_scenes), cfg.frames_per_scene, offset_seed=cfg.seed)
    train = bank_features(model, bank)
    select = selection_features(model, cfg)
    state_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"train": train, "select": select}, tmp)
    os.replace(tmp, path)
    log(
        f"features: {len(train['ctx'])} training and {len(select['ctx'])} selection windows ({time.perf_counter() - t0:.0f} s)"
    )
    return train, select


def _model_to_finetune(cfg: TrajFinetuneConfig) -> NeuralWorldModel:
    """The checkpoint of ``init`` (a ``cv_residual`` TrajDiT), extended to read ``traj_motion`` motions."""
    model = load_checkpoint(cfg.init)
    if model.config.traj_target != "cv_residual":
        raise ValueError(f"train-traj needs a cv_residual TrajDiT, {cfg.init!r} has {model.config.traj_target!r}")
    return with_motion(model, cfg.traj_motion)


def _motion_noise(
    cfg: TrajFinetuneConfig, model: NeuralWorldModel, select: dict, log
) -> tuple[torch.Tensor | None, dict[str, dict]]:
    """The std of the motion noise (``None`` without ``motion_noise``), from init's TrajDiT, and the
    selections the score is the mean over (by the prefix of their ratios' names)."""
    noise_std = None  # from init's TrajDiT (before a resumed state is loaded)
    selections = {"": select}  # scored by the mean of their scores
    if cfg.noise_uniform and cfg.motion_noise <= 0:
        raise ValueError("--noise-uniform needs --motion-noise > 0")
    if cfg.motion_noise > 0:
        noise_std = cfg.motion_noise * first_pose_error(model, select, cfg.diffusion_steps)
        log(f"motion noise std (x, y, yaw): {[round(v, 5) for v in noise_std.tolist()]}")
        # the selection too: its windows' motions with noise of that size (drawn once), a stand-in for
        # the closed loop, where the motions are the model's own
        sel_gen = torch.Generator().manual_seed(cfg.seed + 7)
        noisy = {**select, **noisy_motion_cond(model, select["motions"], noise_std, sel_gen)}
        selections = {"clean ": select, "noisy ": noisy} if cfg.noise_uniform else {"": noisy}
    return noise_std, selections


@dataclass
class _FinetuneRun:
    """What the sections of one :func:`finetune` run share (the resumable state among it)."""

    cfg: TrajFinetuneConfig
    model: NeuralWorldModel
    train: dict[str, torch.Tensor]
    selections: dict[str, dict]
    noise_std: torch.Tensor | None
    state_path: Path
    log: Callable[..., None]
    traj: TrajDiT = field(init=False)
    ema: TrajDiT = field(init=False)
    opt: torch.optim.Optimizer = field(init=False)
    gen: torch.Generator = field(init=False)
    rng: np.random.Generator = field(init=False)
    step: int = 0
    used_s: float = 0.0
    history: list[dict] = field(default_factory=list)
    best: dict = field(default_factory=dict)
    t_loop: float = 0.0

    def __post_init__(self) -> None:
        cfg = self.cfg
        self.traj = self.model.traj
        self.ema = copy.deepcopy(self.traj)
        self.traj.requires_grad_(True)
        self.traj.train()
        self.opt = torch.optim.AdamW(self.traj.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)

    def loop_s(self) -> float:
        return self.used_s + time.perf_counter() - self.t_loop


def _resume_finetune(run: _FinetuneRun) -> None:
    """With ``resume``, loads the saved state (weights, EMA, optimizer, RNGs, log, best)."""
    if run.cfg.resume and run.state_path.exists():
        st = torch.load(run.state_path, weights_only=False)
        run.traj.load_state_dict(st["traj"])
        run.ema.load_state_dict(st["ema"])
        run.opt.load_state_dict(st["opt"])
        run.gen.set_state(st["gen"])
        run.rng.bit_generator.state = st["rng"]
        run.step, run.used_s, run.history, run.best = st["step"], st["used_s"], st["history"], st["best"]
        run.log(f"resumed at step {run.step} ({run.used_s / 60:.1f} min used)")


def _save_finetune_state(run: _FinetuneRun) -> None:
    """Writes the resumable state into the state directory."""
    st: dict[str, Any] = {"traj": run.traj.state_dict(), "ema": run.ema.state_dict(), "opt": run.opt.state_dict()}
    st.update(gen=run.gen.get_state(), rng=run.rng.bit_generator.state, step=run.step, used_s=run.loop_s())
    st.update(history=run.history, best=run.best)
    tmp = run.state_path.with_name(run.state_path.name + ".tmp")
    torch.save(st, tmp)
    os.replace(tmp, run.state_path)


def _evaluate_ema(run: _FinetuneRun) -> dict:
    """The EMA's open-loop ratios on the selections (with several, each prefixed, and their mean score)."""
    cfg, model = run.cfg, run.model
    keep = model.traj
    model.traj = run.ema
    run.ema.eval()
    try:
        parts = {
            name: open_loop_ratios(model, sel, cfg.diffusion_steps, cfg.select_draws)
            for name, sel in run.selections.items()
        }
    finally:
        model.traj = keep
    if len(parts) == 1:
        return parts[""]
    r = {f"{name}{k}": v for name, p in parts.items() for k, v in p.items()}
    r["score"] = float(np.mean([p["score"] for p in parts.values()]))
    return r


def _finetune_step(run: _FinetuneRun) -> float:
    """One optimizer step of TrajDiT on a batch of cached windows (motions noised with the motion
    noise) and the EMA's update; returns the loss."""
    cfg, model, train = run.cfg, run.model, run.train
    n, h = len(train["ctx"]), model.traj_len
    j = torch.from_numpy(run.rng.integers(0, n, cfg.batch_size))
    data = train["data"][j]
    t = sample_t(cfg.batch_size, h, run.gen)
    x, _ = flow_pair(data, t, run.gen)
    if run.noise_std is not None:
        moved = noisy_motion_cond(model, train["motions"][j], run.noise_std, run.gen, cfg.noise_uniform)
        prior, motion = moved["prior"], moved.get("motion")
    else:
        prior, motion = train["prior"][j], (train["motion"][j] if "motion" in train else None)
    loss = traj_loss(model.config, run.traj(x, t, train["ctx"][j], prior, motion), data)
    for group in run.opt.param_groups:
        group["lr"] = cfg.lr * min(1.0, (run.step + 1) / max(1, cfg.warmup_steps))
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(run.traj.parameters(), cfg.grad_clip)
    run.opt.step()
    run.step += 1
    ema_update(list(run.ema.parameters()), list(run.traj.parameters()), cfg.ema_decay, run.step)
    return float(loss.detach())


def _finetune_loop(run: _FinetuneRun) -> None:
    """The training loop, up to ``steps`` or the time budget, with the selection every ``eval_every``
    steps (keeping the best EMA) and the saved states."""
    cfg = run.cfg
    run.t_loop = last_save = time.perf_counter()
    while run.step < cfg.steps and run.loop_s() < cfg.minutes * 60:
        loss = _finetune_step(run)
        step = run.step
        if step % cfg.eval_every == 0:
            r = _evaluate_ema(run)
            run.history.append({"step": step, "loss": loss, "ratios": r, "minutes": run.loop_s() / 60})
            mark = ""
            if r["score"] < run.best["ratios"]["score"]:
                run.best = {"step": step, "ratios": r, "weights": copy.deepcopy(run.ema.state_dict())}
                mark = " (best)"
            run.log(f"step {step} loss {loss:.4f} {_fmt(r)} {run.loop_s() / 60:.1f} min{mark}")
        if time.perf_counter() - last_save > cfg.checkpoint_minutes * 60:
            _save_finetune_state(run)
            last_save = time.perf_counter()


def _write_finetuned(run: _FinetuneRun, out: Path) -> None:
    """Writes the checkpoint with the best EMA as its TrajDiT, and its record ``<out>.traj.json``."""
    cfg, best = run.cfg, run.best
    run.model.traj = run.ema
    run.ema.load_state_dict(best["weights"])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    save_checkpoint(run.model, tmp)
    os.replace(tmp, out)
    record = {
        "config": cfg.to_dict(),
        "best_step": best["step"],
        "best": best["ratios"],
        "steps": run.step,
        "minutes": round(run.loop_s() / 60, 2),
        "threads": cfg.threads,
        "motion_noise_std": None if run.noise_std is None else run.noise_std.tolist(),
        "history": run.history,
    }
    out.with_suffix(".traj.json").write_text(json.dumps(record, indent=1))
    run.log(f"wrote {out} (EMA of step {best['step']}: {_fmt(best['ratios'])})")


def finetune(cfg: TrajFinetuneConfig) -> Path:
    """Run (or resume) the fine-tune; returns the written checkpoint."""
    if not cfg.init or not cfg.out:
        raise ValueError("--init and --out are required")
    torch.set_num_threads(max(1, cfg.threads))
    log = (lambda *a: print(*a, flush=True)) if cfg.progress else (lambda *a: None)
    out = Path(cfg.out)
    state_dir = Path(cfg.state_dir) if cfg.state_dir else out.parent
    model = _model_to_finetune(cfg)
    train, select = _load_features(model, cfg, state_dir, log)
    noise_std, selections = _motion_noise(cfg, model, select, log)
    run = _FinetuneRun(cfg, model, train, selections, noise_std, state_dir / f"{out.stem}.traj-state.pt", log)
    _resume_finetune(run)
    if not run.best:
        r = _evaluate_ema(run)
        run.best = {"step": 0, "ratios": r, "weights": copy.deepcopy(run.ema.state_dict())}
        run.history.append({"step": 0, "ratios": r})
        log(f"step 0 (the initial weights): {_fmt(r)}")
    _finetune_loop(run)
    _save_finetune_state(run)
    _write_finetuned(run, out)
    return out


def _fmt(r: dict) -> str:
    return " ".join(f"{k} {v:.3f}" for k, v in r.items())


# -- CLI ------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    """One flag per :class:`TrajFinetuneConfig` field (type, default and help from the field)."""
    p = argparse.ArgumentParser(prog="disk train-traj", description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(TrajFinetuneConfig):
        flag = "--" + f.name.replace("_", "-")
        help_ = f"{f.metadata['help']} (default: {f.default})"
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default, help=help_)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    finetune(TrajFinetuneConfig(**vars(a)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
