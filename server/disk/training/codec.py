"""Training of the learnt frame codec (:class:`disk.models.codec.ConvCodec`) on world frames.

The codec is trained first and alone (a plain autoencoder: MSE + 0.1 L1 on pixels in [0, 1]), on
random crops of frames of training scenes (convolutions are translation-equivariant, and a crop of
a quarter of the frame makes a step four times cheaper); its validation PSNR is measured on whole
frames of validation scenes (seeds >= 1 000 000, never trained on). After the run the per-channel
mean and standard deviation of the latent over training frames are stored in the codec, so the
world model sees unit-scale latents.

The result is a safetensors file with the ``codec.*`` weights and, in its metadata, the codec's
sizes; :func:`disk.training.train.train` embeds it (frozen) into the world model's checkpoint.
The run is resumable: every ``checkpoint_minutes`` the weights, the optimizer and the RNG states go
to ``<out>.state.pt``, and ``--resume`` continues from there.

Run: ``disk train-codec --minutes 14 --out out/train/codec.safetensors`` (``make train`` runs it
before ``disk train``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file

from ..models.codec import ConvCodec
from .data import SceneBank, training_seeds

FORMAT = "disk-codec-v1"


@dataclass
class CodecConfig:
    out: str = "out/train/codec.safetensors"
    image_size: tuple = (64, 128)
    downsample: int = 8
    channels: int = 16
    widths: tuple = (32, 64, 128, 128)
    num_scenes: int = 120
    frames_per_scene: int = 40
    val_scenes: int = 8
    val_frames: int = 8
    seed: int = 0
    steps: int = 100_000
    minutes: float | None = 15.0
    batch_size: int = 16
    crop: tuple = (32, 64)
    lr: float = 2e-3
    min_lr_ratio: float = 0.05
    warmup_steps: int = 50
    l1_weight: float = 0.1
    threads: int = 2
    log_every: int = 50
    val_every: int = 200
    checkpoint_minutes: float = 3.0
    resume: bool = False
    progress: bool = True
    workers: int | None = None
    # fine-tune the decoder of the codec at ``init`` (encoder and latent statistics frozen: the
    # latent, and so a world model trained in it, stays exactly the same)
    init: str | None = None
    decoder_only: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("image_size", "widths", "crop"):
            d[k] = list(d[k])
        return d


def codec_meta(codec: ConvCodec) -> dict:
    return {
        "image_size": list(codec.image_size),
        "downsample": codec.image_size[0] // codec.grid[0],
        "channels": codec.channels,
        "widths": list(codec_widths(codec)),
    }


def codec_widths(codec: ConvCodec) -> list:
    return [m.out_channels for m in codec.net.encoder if isinstance(m, torch.nn.Conv2d)][:-1]


def save_codec(codec: ConvCodec, path, extra: dict | None = None) -> None:
    tensors = {
        f"codec.{k}": v.detach().to("cpu", torch.float32).contiguous() for k, v in codec.net.state_dict().items()
    }
    meta = {"format": FORMAT, "codec": json.dumps(codec_meta(codec))}
    if extra:
        meta["record"] = json.dumps(extra, default=float)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, os.fspath(tmp), metadata=meta)
    os.replace(tmp, path)


def load_codec(path) -> ConvCodec:
    """The codec stored by :func:`save_codec` (``ValueError`` on a file that is not one)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"codec file {path!r} does not exist")
    with safe_open(path, framework="pt", device="cpu") as f:
        meta = f.metadata() or {}
        tensors = {k[len("codec.") :]: f.get_tensor(k) for k in f.keys() if k.startswith("codec.")}
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path!r} is not a codec file (format {meta.get('format')!r}, expected {FORMAT!r})")
    m = json.loads(meta["codec"])
    codec = ConvCodec(tuple(m["image_size"]), int(m["downsample"]), int(m["channels"]), m["widths"])
    codec.net.load_state_dict(tensors, strict=True)
    return codec


def init_codec(path) -> ConvCodec:
    """The codec of ``path``: a codec file, or the conv codec embedded in a world-model checkpoint
    (to fine-tune the decoder of a shipped model)."""
    from ..models.checkpoint import FORMAT as MODEL_FORMAT
    from ..models.checkpoint import load_checkpoint

    meta: dict[str, str] = {}
    if os.path.isfile(path):
        with safe_open(os.fspath(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
    if meta.get("format") == MODEL_FORMAT:
        model = load_checkpoint(path)
        if not isinstance(model.codec, ConvCodec):
            raise ValueError(f"checkpoint {os.fspath(path)!r} has a {model.config.codec!r} codec, not a conv codec")
        return model.codec
    return load_codec(path)


def _to_float(frames_u8: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames_u8).permute(0, 3, 1, 2).float() / 255.0


def psnr_of(codec: ConvCodec, frames_u8: np.ndarray, batch: int = 32) -> float:
    """Reconstruction PSNR [dB] (pixels in [0, 1], MSE over all frames, clamped output)."""
    was = codec.net.training
    codec.net.eval()
    se, n = 0.0, 0
    with torch.no_grad():
        for a in range(0, len(frames_u8), batch):
            x = _to_float(frames_u8[a : a + batch])
            y = codec.net.decode_raw(codec.net.encode_raw(x)).clamp(0, 1)
            se += float(((y - x) ** 2).sum())
            n += x.numel()
    codec.net.train(was)
    return 10.0 * math.log10(1.0 / max(se / n, 1e-12))


@torch.no_grad()
def set_latent_stats(codec: ConvCodec, frames_u8: np.ndarray, batch: int = 64) -> None:
    zs = [codec.net.encode_raw(_to_float(frames_u8[a : a + batch])) for a in range(0, len(frames_u8), batch)]
    z = torch.cat(zs).transpose(0, 1).reshape(codec.channels, -1)
    codec.net.mean.copy_(z.mean(1))
    codec.net.std.copy_(z.std(1).clamp_min(1e-3))


def _codec_frames(cfg: CodecConfig, bank: SceneBank | None, val_frames: np.ndarray | None):
    """The training frames (of ``bank``, or of scenes rendered now) and the validation frames."""
    if bank is None:
        bank = SceneBank(
            training_seeds("train", cfg.num_scenes),
            cfg.frames_per_scene,
            image_size=cfg.image_size,
            workers=cfg.workers,
            offset_seed=cfg.seed + 7,
            progress=cfg.progress,
        )
    if val_frames is None:
        vb = SceneBank(
            training_seeds("val", cfg.val_scenes),
            max(cfg.val_frames, 12),
            image_size=cfg.image_size,
            workers=cfg.workers,
            offset_seed=cfg.seed + 8,
        )
        val_frames = vb.frames[:, : cfg.val_frames].reshape(-1, *vb.frames.shape[2:])
    return bank.frames.reshape(-1, *bank.frames.shape[2:]), val_frames


def _codec_to_train(cfg: CodecConfig) -> ConvCodec:
    """The codec to train (fresh, from ``seed``, or that of ``init``), its network set to train
    (the encoder frozen with ``decoder_only``)."""
    torch.manual_seed(cfg.seed)
    if cfg.init:
        codec = init_codec(cfg.init)
        if codec_meta(codec) != codec_meta(ConvCodec(tuple(cfg.image_size), cfg.downsample, cfg.channels, cfg.widths)):
            raise ValueError(f"codec {cfg.init!r} has sizes {codec_meta(codec)}, not the configured ones")
    else:
        codec = ConvCodec(tuple(cfg.image_size), cfg.downsample, cfg.channels, cfg.widths)
    if cfg.decoder_only and not cfg.init:
        raise ValueError("decoder_only needs init (the codec whose decoder is fine-tuned)")
    net = codec.net
    net.train()
    net.requires_grad_(True)
    if cfg.decoder_only:
        net.encoder.eval()
        net.encoder.requires_grad_(False)
    return codec


@dataclass
class _CodecRun:
    """What the sections of one :func:`train_codec` run share (the resumable state among it)."""

    cfg: CodecConfig
    codec: ConvCodec
    frames: np.ndarray
    val_frames: np.ndarray
    log: Callable[..., None]
    params: list = field(init=False)
    opt: torch.optim.Optimizer = field(init=False)
    rng: np.random.Generator = field(init=False)
    step: int = 0
    used_s: float = 0.0
    history: list[dict] = field(default_factory=list)
    val_history: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.params = [p for p in self.codec.net.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.params, lr=self.cfg.lr, betas=(0.9, 0.99))
        self.rng = np.random.default_rng(self.cfg.seed)

    @property
    def state_path(self) -> Path:
        out = Path(self.cfg.out)
        return out.with_name(out.name + ".state.pt")


def _resume_codec(run: _CodecRun) -> None:
    """With ``resume``, loads the saved state (weights, optimizer, RNGs, counters, histories)."""
    if run.cfg.resume and run.state_path.exists():
        st = torch.load(run.state_path, weights_only=False)
        run.codec.net.load_state_dict(st["net"])
        run.opt.load_state_dict(st["opt"])
        run.rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        run.step, run.used_s, run.history, run.val_history = st["step"], st["used_s"], st["history"], st["val_history"]
        run.log(f"resumed codec training at step {run.step} ({run.used_s / 60:.1f} min used)")


def _save_codec_state(run: _CodecRun) -> None:
    """Writes the resumable state next to the output."""
    tmp = run.state_path.with_name(run.state_path.name + ".tmp")
    torch.save(
        {
            "net": run.codec.net.state_dict(),
            "opt": run.opt.state_dict(),
            "rng": run.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "step": run.step,
            "used_s": run.used_s,
            "history": run.history,
            "val_history": run.val_history,
            "config": run.cfg.to_dict(),
        },
        tmp,
    )
    os.replace(tmp, run.state_path)


def _codec_step(run: _CodecRun, prog: float) -> tuple[float, float]:
    """One optimizer step on a batch of random (flipped) crops at the run's ``prog``ress; returns
    the learning rate and the loss."""
    cfg, net, rng, frames = run.cfg, run.codec.net, run.rng, run.frames
    ch, cw = cfg.crop
    h, w = cfg.image_size
    lr = (
        cfg.lr
        * min(1.0, (run.step + 1) / cfg.warmup_steps)
        * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, prog))))
    )
    for g in run.opt.param_groups:
        g["lr"] = lr
    idx = rng.integers(0, len(frames), cfg.batch_size)
    # crops aligned to the downsampling, so a crop's latent grid is a piece of the frame's
    r0 = rng.integers(0, (h - ch) // cfg.downsample + 1, cfg.batch_size) * cfg.downsample
    c0 = rng.integers(0, (w - cw) // cfg.downsample + 1, cfg.batch_size) * cfg.downsample
    crops = np.stack([frames[i, r : r + ch, c : c + cw] for i, r, c in zip(idx, r0, c0)])
    x = _to_float(crops)
    if rng.random() < 0.5:
        x = x.flip(-1)
    if cfg.decoder_only:
        with torch.no_grad():
            z = net.encode_raw(x)
        y = net.decode_raw(z)
    else:
        y = net.decode_raw(net.encode_raw(x))
    loss = F.mse_loss(y, x) + cfg.l1_weight * (y - x).abs().mean()
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(run.params, 1.0)
    run.opt.step()
    run.step += 1
    return lr, float(loss.detach())


def _codec_loop(run: _CodecRun) -> None:
    """The training loop, up to ``steps`` or the time budget, with its log, validation and states."""
    cfg = run.cfg
    budget = cfg.minutes * 60.0 if cfg.minutes else None
    t_seg = time.perf_counter()
    last_ckpt = t_seg
    acc, n_acc = 0.0, 0
    while run.step < cfg.steps and (budget is None or run.used_s + time.perf_counter() - t_seg < budget):
        prog = max(run.step / cfg.steps, (run.used_s + time.perf_counter() - t_seg) / budget if budget else 0.0)
        lr, loss = _codec_step(run, prog)
        step = run.step
        acc += loss
        n_acc += 1
        if step % cfg.log_every == 0:
            run.history.append(
                {
                    "step": step,
                    "loss": acc / n_acc,
                    "lr": lr,
                    "time_s": round(run.used_s + time.perf_counter() - t_seg, 1),
                }
            )
            acc, n_acc = 0.0, 0
            h = run.history[-1]
            run.log(f"codec step {step} loss {h['loss']:.5f} lr {lr:.1e} ({h['time_s']:.0f} s)")
        if cfg.val_every and step % cfg.val_every == 0:
            run.val_history.append({"step": step, "psnr": psnr_of(run.codec, run.val_frames)})
            run.log(f"codec step {step} validation PSNR {run.val_history[-1]['psnr']:.2f} dB")
        if time.perf_counter() - last_ckpt > 60.0 * cfg.checkpoint_minutes:
            run.used_s += time.perf_counter() - t_seg
            t_seg = time.perf_counter()
            _save_codec_state(run)
            last_ckpt = t_seg
    run.used_s += time.perf_counter() - t_seg


def _finish_codec(run: _CodecRun) -> None:
    """The latent statistics, the PSNRs and the saved codec with its record."""
    cfg, codec, frames = run.cfg, run.codec, run.frames
    out = Path(cfg.out)
    codec.net.eval()
    codec.net.requires_grad_(False)
    stat_idx = np.random.default_rng(cfg.seed + 1).choice(len(frames), min(1024, len(frames)), replace=False)
    if not cfg.decoder_only:
        set_latent_stats(codec, frames[np.sort(stat_idx)])
    val_psnr = psnr_of(codec, run.val_frames)
    record = {
        "config": cfg.to_dict(),
        "steps_done": run.step,
        "train_s": round(run.used_s, 1),
        "val_psnr_db": val_psnr,
        "val_frames": int(len(run.val_frames)),
        "train_psnr_db": psnr_of(codec, frames[np.sort(stat_idx)][:256]),
        "history": run.history,
        "val_history": run.val_history,
    }
    save_codec(codec, out, record)
    out.with_suffix(".json").write_text(json.dumps(record, indent=1, default=float))
    run.log(
        f"codec saved to {out}: validation PSNR {val_psnr:.2f} dB after {run.step} steps ({run.used_s / 60:.1f} min)"
    )


def train_codec(cfg: CodecConfig, bank: SceneBank | None = None, val_frames: np.ndarray | None = None) -> ConvCodec:
    """Trains the codec (or resumes its run) and saves it to ``cfg.out``; returns it."""
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, int(cfg.threads)))
    log = (lambda *a: print(*a, flush=True)) if cfg.progress else (lambda *a: None)
    frames, val_frames = _codec_frames(cfg, bank, val_frames)
    log(
        f"codec data: {len(frames)} training frames, {len(val_frames)} validation frames "
        f"({time.perf_counter() - t_start:.0f} s)"
    )
    run = _CodecRun(cfg, _codec_to_train(cfg), frames, val_frames, log)
    _resume_codec(run)
    _codec_loop(run)
    _save_codec_state(run)
    _finish_codec(run)
    return run.codec


def swap_decoder(checkpoint, codec_path, out) -> None:
    """Writes ``checkpoint`` with the codec of ``codec_path`` to ``out``, provided the two codecs
    share the encoder and the latent statistics exactly (a decoder fine-tune): the world model
    then sees the very latents it was trained on."""
    from ..models.checkpoint import load_checkpoint, save_checkpoint

    model = load_checkpoint(checkpoint)
    new = load_codec(codec_path)
    if not isinstance(model.codec, ConvCodec) or codec_meta(model.codec) != codec_meta(new):
        raise ValueError(f"checkpoint {checkpoint!r} has no conv codec of the sizes of {codec_path!r}")
    old_sd, new_sd = model.codec.net.state_dict(), new.net.state_dict()
    differ = [k for k in old_sd if not k.startswith("decoder.") and not torch.equal(old_sd[k], new_sd[k])]
    if differ:
        raise ValueError(
            f"codec {codec_path!r} changes the latent ({len(differ)} encoder/statistics "
            f"tensors differ, e.g. {differ[:3]}): only a decoder fine-tune may be swapped in"
        )
    model.codec.net.load_state_dict(new_sd)
    save_checkpoint(model, out)


def main(argv: Sequence[str] | None = None) -> int:
    d = CodecConfig()
    p = argparse.ArgumentParser(
        prog="disk train-codec", description="Train the convolutional frame codec on world frames."
    )
    p.add_argument("--out", default=d.out)
    p.add_argument("--minutes", type=float, default=d.minutes)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--channels", type=int, default=d.channels)
    p.add_argument("--widths", type=int, nargs="+", default=list(d.widths))
    p.add_argument("--num-scenes", type=int, default=d.num_scenes)
    p.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--resume", action="store_true")
    p.add_argument(
        "--init", default=None, help="start from this codec file (or the codec of this world-model checkpoint)"
    )
    p.add_argument("--bank", default=None, help="train on the frames of this saved SceneBank (disk train's cache)")
    p.add_argument(
        "--decoder-only", action="store_true", help="fine-tune only the decoder of --init (the latent stays the same)"
    )
    p.add_argument(
        "--swap-into",
        nargs=2,
        metavar=("CHECKPOINT", "OUT"),
        default=None,
        help="no training: write CHECKPOINT with the decoder of --init to OUT",
    )
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if a.swap_into:
        if not a.init:
            p.error("--swap-into needs --init (the fine-tuned codec)")
        swap_decoder(a.swap_into[0], a.init, a.swap_into[1])
        return 0
    cfg = CodecConfig(
        out=a.out,
        minutes=a.minutes,
        steps=a.steps,
        batch_size=a.batch_size,
        lr=a.lr,
        channels=a.channels,
        widths=tuple(a.widths),
        num_scenes=a.num_scenes,
        frames_per_scene=a.frames_per_scene,
        threads=a.threads,
        seed=a.seed,
        resume=a.resume,
        progress=not a.quiet,
        init=a.init,
        decoder_only=a.decoder_only,
    )
    train_codec(cfg, bank=SceneBank.load(a.bank) if a.bank else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
