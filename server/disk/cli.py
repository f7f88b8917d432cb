"""The ``disk`` command line: ``disk rollout``, ``disk replay``, ``disk world``.

``disk rollout`` runs a closed-loop rollout on the embedded engine and writes, into ``--out``:
``frames/`` (PNG per rollout step), ``rollout.mp4`` (or ``.gif`` without PyAV) with the predicted
trajectory drawn in, ``poses.json``, ``skip_patterns/step_NNN.png`` (the paper's Figure 4 per
rollout step), ``trajectory.png`` (top-down path) and ``summary.json``; ``--trace FILE`` writes the
trace of sample ``--sample`` in the schema of ``disk-algorithm.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import typing
from pathlib import Path
from typing import Optional, Sequence

from pydantic import ValidationError

from .models.registry import ROLLOUT_MODELS
from .schemas import DiskConfig, Gate
from .settings import Settings, get_settings

# DiskConfig field -> command-line flag
FLAGS = {
    "policy": "--policy",
    "reuse": "--reuse",
    "diffusion_steps": "--diffusion-steps",
    "theta": "--theta",
    "warmup": "--warmup",
    "max_skips": "--max-skips",
    "eps": "--eps",
    "gamma": "--gamma",
    "lambda": "--lambda",
    "lambda_": "--lambda",
    "gate": "--gate",
    "uniform_steps": "--uniform-steps",
}


def _config_error(err: ValidationError) -> str:
    msgs = []
    for e in err.errors():
        loc = e.get("loc") or ()
        msg = e["msg"].removeprefix("Value error, ")
        if loc:
            flag = FLAGS.get(str(loc[0]), str(loc[0]))
            msgs.append(f"{flag}: {msg} (got {e.get('input')!r})")
        else:
            for field, flag in FLAGS.items():
                msg = msg.replace(f"{field} ", f"{flag} ").replace(f"({field}", f"({flag}")
            msgs.append(msg)
    return "; ".join(msgs)


def disk_config_from_args(args: argparse.Namespace) -> DiskConfig:
    values = {
        "policy": args.policy,
        "reuse": args.reuse,
        "diffusion_steps": args.diffusion_steps,
        "theta": args.theta,
        "warmup": args.warmup,
        "max_skips": args.max_skips,
        "eps": args.eps,
        "gamma": args.gamma,
        "lambda": args.lambda_,
        "gate": args.gate,
        "uniform_steps": args.uniform_steps,
    }
    return DiskConfig.model_validate({k: v for k, v in values.items() if v is not None})


def add_disk_arguments(p: argparse.ArgumentParser) -> None:
    """The DISK settings as flags (defaults: those of ``disk-algorithm.md``, via DiskConfig)."""
    d = DiskConfig()
    g = p.add_argument_group("DISK settings")
    g.add_argument("--policy", choices=["disk", "none", "uniform"], help=f"default {d.policy}")
    g.add_argument("--reuse", choices=["hold", "linear"], help=f"how a skipped step forms its velocity (default {d.reuse})")
    g.add_argument("--diffusion-steps", type=int, metavar="K", help=f"default {d.diffusion_steps}")
    g.add_argument("--theta", type=float, help=f"relative tolerance of the smoothness test (default {d.theta})")
    g.add_argument("--warmup", type=int, metavar="W", help=f"warm-up steps (default {d.warmup})")
    g.add_argument("--max-skips", type=int, metavar="C_MAX", help=f"max consecutive skips (default {d.max_skips})")
    g.add_argument("--eps", type=float, help=f"stall threshold (default {d.eps})")
    g.add_argument("--gamma", type=float, help=f"warm-up seeding gain (default {d.gamma})")
    g.add_argument("--lambda", dest="lambda_", type=float, help=f"threshold seeding gain (default {d.lambda_})")
    g.add_argument("--gate", choices=list(typing.get_args(Gate)), help=f"default {d.gate} (the paper's)")
    g.add_argument("--uniform-steps", type=int, metavar="N", help="policy uniform: computed steps per branch (default K/2)")


def build_parser() -> argparse.ArgumentParser:
    settings = get_settings()
    parser = argparse.ArgumentParser(
        prog="disk", description="DISK-Serve: dynamic inference skipping for driving world models",
        epilog="also: disk train-codec ... (train the frame codec), disk train ... (train the tiny model on the world), "
               "disk eval ... (the evaluation), disk convert-epona ... (Epona's released weights into a checkpoint); "
               "see --help of each",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"disk {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    r = sub.add_parser("rollout", help="a closed-loop rollout on the embedded engine")
    r.add_argument("--steps", type=int, required=True, metavar="S", help="rollout steps (frames to generate)")
    r.add_argument("--seed", type=int, required=True, metavar="N", help="sample b uses world scene N+b and noise seed N+b")
    r.add_argument("--scenario", default=None, help="a built-in scenario preset of the world (default: drawn from the seed)")
    r.add_argument("--model", choices=list(ROLLOUT_MODELS), default=settings.model)
    r.add_argument("--checkpoint", default=settings.checkpoint, metavar="PATH",
                   help="a safetensors checkpoint, or a folder from disk convert-epona (default: packaged weights)")
    r.add_argument("--batch", type=int, default=1, metavar="B", help="samples rolled out together")
    r.add_argument("--sample", type=int, default=0, metavar="I", help="the sample whose frames, poses and trace are written")
    r.add_argument("--device", default=settings.device)
    r.add_argument("--threads", type=int, default=settings.threads, help="torch intra-op threads")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--trace", default=None, metavar="FILE", help="write the trace of sample I (disk-algorithm.md schema)")
    r.add_argument("--no-video", action="store_true", help="skip the video and the per-step figures")
    add_disk_arguments(r)
    r.set_defaults(handler=cmd_rollout, subparser=r)

    rp = sub.add_parser("replay", help="replay a trace: re-derive every decision from its diffs")
    rp.add_argument("trace", metavar="FILE")
    rp.set_defaults(handler=cmd_replay, subparser=rp)

    w = sub.add_parser("world", help="render a scene of the synthetic world")
    w.add_argument("--seed", type=int, required=True)
    w.add_argument("--out", required=True, metavar="DIR")
    w.add_argument("--frames", type=int, default=30)
    w.set_defaults(handler=cmd_world, subparser=w)

    t = sub.add_parser("triton", help="run the bundled Triton Inference Server on the model repository (CPU)")
    t.add_argument("--model-repository", default=None, metavar="DIR", help="default: the repository's model_repository/")
    t.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    t.add_argument("--http-port", type=int, default=8000)
    t.add_argument("--grpc-port", type=int, default=8001)
    t.add_argument("--metrics-port", type=int, default=8002)
    t.add_argument("--model-config-name", default=None, metavar="NAME", help="configs/NAME.pbtxt of each model (cpu, gpu)")
    t.add_argument("--model", choices=list(ROLLOUT_MODELS), default=None, help="sets DISK_MODEL for the models")
    t.add_argument("--checkpoint", default=None, metavar="PATH", help="sets DISK_CHECKPOINT for the models")
    t.add_argument("--log-verbose", type=int, default=0)
    t.set_defaults(handler=cmd_triton, subparser=t)

    g = sub.add_parser("serve", help="run the HTTP gateway (embedded engine, or Triton with --triton-url)")
    g.add_argument("--backend", choices=["auto", "embedded", "triton"], default=None)
    g.add_argument("--triton-url", action="append", default=None, metavar="HOST:PORT", help="a Triton gRPC address (repeatable)")
    g.add_argument("--triton-dns", default=None, metavar="NAME:PORT", help="find the Triton servers by DNS (every address of NAME)")
    g.add_argument("--host", default=None)
    g.add_argument("--port", type=int, default=None)
    g.add_argument("--model", choices=list(ROLLOUT_MODELS), default=None)
    g.add_argument("--checkpoint", default=None, metavar="PATH",
                   help="a safetensors checkpoint, or a folder from disk convert-epona (embedded backend)")
    g.add_argument("--api-key", action="append", default=None, help="require this API key (repeatable)")
    g.add_argument("--max-concurrency", type=int, default=None)
    g.add_argument("--session-url", default=None, metavar="URL", help=Settings.model_fields["session_url"].description)
    g.set_defaults(handler=cmd_serve, subparser=g)
    return parser


# -- disk rollout ------------------------------------------------------------------------------
def _check_rollout_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> DiskConfig:
    settings = get_settings()
    if not 1 <= args.steps <= settings.max_rollout_steps:
        parser.error(f"--steps must be in [1, {settings.max_rollout_steps}], got {args.steps}")
    if not 1 <= args.batch <= settings.max_batch:
        parser.error(f"--batch must be in [1, {settings.max_batch}], got {args.batch}")
    if not 0 <= args.sample < args.batch:
        parser.error(f"--sample must be in [0, {args.batch - 1}] (--batch {args.batch}), got {args.sample}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.threads is not None and not 1 <= args.threads <= 256:
        parser.error(f"--threads must be in [1, 256], got {args.threads}")
    if args.checkpoint is not None and not Path(args.checkpoint).exists():
        parser.error(f"--checkpoint: no such file or folder: {args.checkpoint}")
    try:
        return disk_config_from_args(args)
    except ValidationError as e:
        parser.error(_config_error(e))
    raise AssertionError("unreachable")


def cmd_rollout(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    config = _check_rollout_args(parser, args)
    import torch

    from .models import load_world_model
    from .orchestration import RolloutEngine, build_trace, write_trace
    from .world import make_scenes, stacked_context

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        loaded = load_world_model(args.model, args.checkpoint, args.device, get_settings().weight_seed)
    except ValueError as e:
        parser.error(f"--checkpoint: {e}" if args.checkpoint else str(e))
    model = loaded.model
    if loaded.random_weights:
        print(
            f"WARNING: no trained weights for model '{args.model}' (no --checkpoint, none packaged): "
            f"using random weights ({loaded.source}); frames and poses are not meaningful",
            file=sys.stderr,
        )
    seeds = [args.seed + b for b in range(args.batch)]
    try:
        scenes = make_scenes(seeds, model.codec.image_size, args.scenario)
    except ValueError as e:
        parser.error(f"--scenario: {e}")
    frames_np, poses_np = stacked_context(scenes, model.context_frames - 1, model.context_frames)
    frames, poses = torch.from_numpy(frames_np), torch.from_numpy(poses_np)

    engine = RolloutEngine(model)
    state = engine.start(frames, poses, seeds)
    from tqdm import tqdm

    results = []  # progress on stderr, off when it is not a terminal (disable=None)
    for _ in tqdm(range(args.steps), desc="rollout", unit="step", file=sys.stderr, disable=None, dynamic_ncols=True):
        results.append(engine.step(state, config))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = write_outputs(out, args, config, loaded, scenes, results, video=not args.no_video)
    if args.trace:
        write_trace(build_trace(config, results, args.sample), args.trace)
    print(human_summary(summary))
    print(peak_memory(torch.device(args.device)))
    print(f"wrote {out}/" + (f" and {args.trace}" if args.trace else ""))
    return 0


def write_outputs(out: Path, args, config: DiskConfig, loaded, scenes, results, video: bool = True) -> dict:
    """The files of ``disk rollout`` for sample ``args.sample``; returns the summary."""
    import numpy as np

    from .orchestration.controller import gate_force
    from .orchestration.trace import step_entry
    from .outputs import evaluation_summary, write_rollout_files

    i = args.sample
    entries = []
    for r in results:
        e = step_entry(r, i)
        e["gate"] = r.gate
        force = gate_force(r.gate, r.records["trajectory"])
        e["gate_steps"] = [] if force is None else np.flatnonzero(force[:, i].numpy()).tolist()
        entries.append(e)
    summary = {
        "model": args.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "config": config.trace_config(),
        "rollout_steps": len(results),
        "batch": results[0].batch,
        "seeds": [args.seed + b for b in range(results[0].batch)],
        "gate_triggers_per_step": [r.gate_triggers().tolist() for r in results],
        **evaluation_summary(
            config.diffusion_steps,
            {b: [r.evaluations(b).tolist() for r in results] for b in ("trajectory", "vision")},
            {key: [r.timings[key] for r in results] for key in results[0].timings},
        ),
    }
    # the world's own ego path over the same frames (the context ends at frame context_frames - 1)
    truth = scenes[i].future_poses(loaded.model.context_frames - 1, horizon=len(results))
    return write_rollout_files(
        out, i, np.stack([r.frames[i].numpy() for r in results]), np.stack([r.trajectory[i].numpy() for r in results]),
        entries, summary, truth=truth, video=video,
    )


def peak_memory(device) -> str:
    """The process's peak resident memory (and the device's peak allocation on CUDA)."""
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    line = f"peak memory: {rss:.2f} GiB resident"
    if device.type == "cuda":
        import torch

        line += f", {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB allocated on {device}"
    return line


def human_summary(s: dict) -> str:
    cfg = s["config"]
    k = cfg["diffusion_steps"]
    ev = s["mean_evaluations_per_step"]
    red = s["reduction_vs_k"]
    ms = s["median_ms_per_step"]
    weights = "random weights" if s["random_weights"] else s["weights"]
    lines = [
        f"model {s['model']} ({weights}), policy {cfg['policy']}, reuse {cfg['reuse']}, K={k}, "
        f"{s['rollout_steps']} rollout steps x batch {s['batch']}",
        "network evaluations per rollout step (mean over samples and steps): "
        f"TrajDiT {ev['trajectory']:.1f}/{k} ({red['trajectory']:.2f}x fewer), "
        f"VisDiT {ev['vision']:.1f}/{k} ({red['vision']:.2f}x fewer)",
        "time per rollout step (median): "
        f"MST {ms['mst']:.1f} ms, TrajDiT {ms['trajectory']:.1f} ms, VisDiT {ms['vision']:.1f} ms, "
        f"decode {ms['decode']:.1f} ms, controller {ms['controller']:.1f} ms, total {ms['total']:.1f} ms",
    ]
    return "\n".join(lines)


# -- disk replay / disk world ------------------------------------------------------------------
def cmd_replay(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .orchestration import replay_trace

    try:
        trace = json.loads(Path(args.trace).read_text())
        report = replay_trace(trace)
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"disk replay: cannot read trace {args.trace}: {e}", file=sys.stderr)
        return 2
    if report.ok:
        print(f"trace {args.trace}: {report.steps} rollout steps, {report.decisions} decisions replayed exactly")
        return 0
    print(f"trace {args.trace}: {len(report.mismatches)} mismatches", file=sys.stderr)
    for m in report.mismatches[:20]:
        print(f"  {m}", file=sys.stderr)
    return 1


def cmd_world(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .viz import render_scene

    if not 1 <= args.frames <= 1000:
        parser.error(f"--frames must be in [1, 1000], got {args.frames}")
    render_scene(args.seed, args.out, frames=args.frames)
    print(f"wrote {args.out}/")
    return 0


def cmd_triton(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .triton.launcher import DEFAULT_MODEL_REPOSITORY, TritonServer, serve_forever

    for flag in ("http_port", "grpc_port", "metrics_port"):
        v = getattr(args, flag)
        if not 1 <= v <= 65535:
            parser.error(f"--{flag.replace('_', '-')} must be in [1, 65535], got {v}")
    repo = Path(args.model_repository) if args.model_repository else DEFAULT_MODEL_REPOSITORY
    if not repo.is_dir():
        parser.error(f"--model-repository: no such folder: {repo}")
    if args.checkpoint is not None and not Path(args.checkpoint).exists():
        parser.error(f"--checkpoint: no such file or folder: {args.checkpoint}")
    env = {}
    if args.model:
        env["DISK_MODEL"] = args.model
    if args.checkpoint:
        env["DISK_CHECKPOINT"] = str(Path(args.checkpoint).resolve())
    # Triton's log file and trace mode: DISK_TRITON_LOG_FILE, DISK_TRITON_TRACE* (disk.settings)
    from .settings import get_settings
    from .triton.launcher import trace_args

    st = get_settings()
    try:
        trace = trace_args(st.triton_trace, st.triton_trace_file or None, st.triton_trace_rate, st.otel_endpoint)
    except ValueError as e:
        parser.error(str(e))
    server = TritonServer(
        model_repository=repo, host=args.host, http_port=args.http_port, grpc_port=args.grpc_port,
        metrics_port=args.metrics_port, model_config_name=args.model_config_name,
        log_verbose=args.log_verbose, env=env, log_file=Path(st.triton_log_file) if st.triton_log_file else None,
        trace=trace,
    )
    return serve_forever(server)


# subcommands with their own argument parsers
DELEGATED = {"eval": "disk.evaluation.runner", "train": "disk.training.train",
             "convert-epona": "disk.models.epona.convert", "train-codec": "disk.training.codec"}


def cmd_serve(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .gateway.server import build_app, run

    update = {}
    if args.checkpoint is not None and not Path(args.checkpoint).exists():
        parser.error(f"--checkpoint: no such file or folder: {args.checkpoint}")
    for key in ("backend", "host", "port", "model", "checkpoint", "max_concurrency", "triton_dns", "session_url"):
        if getattr(args, key) is not None:
            update[key] = getattr(args, key)
    if args.triton_url:
        update["triton_urls"] = ",".join(args.triton_url)
    if args.api_key:
        update["api_keys"] = ",".join(args.api_key)
    try:
        settings = Settings(**{**get_settings().model_dump(), **update})
    except ValidationError as e:
        parser.error("; ".join(f"--{str(x['loc'][0]).replace('_', '-')}: {x['msg']}" for x in e.errors()))
    if settings.resolved_backend == "triton" and not (settings.triton_url_list or settings.triton_dns):
        parser.error("--triton-url: the triton backend needs at least one address (or --triton-dns)")
    try:
        app = build_app(settings)
    except ValueError as e:
        parser.error(str(e))
    run(app, settings)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATED:
        import importlib

        return importlib.import_module(DELEGATED[argv[0]]).main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.handler(args.subparser, args)


if __name__ == "__main__":
    sys.exit(main())
