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
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from disk_client.errors import describe_validation_error
from disk_client.flags import add_model_flags, given, namer
from disk_client.protocol import CALIBRATED_POLICIES, DiskConfig, RolloutRequest

from .models.registry import ROLLOUT_MODELS
from .settings import Settings, get_settings

# the request fields and service settings ``disk rollout`` takes (its DISK settings: every field)
ROLLOUT_REQUEST = ("steps", "seed", "batch", "scenario", "trace_sample")
ROLLOUT_SETTINGS = ("model", "checkpoint", "device", "threads")


def fail(parser: argparse.ArgumentParser, err: ValidationError, *flag_maps, model=None) -> None:
    """Exit 2 with the one formatter's message, each field named by its flag."""
    parser.error(
        describe_validation_error(err, flat=True, name=namer(*flag_maps, model=model), hidden=Settings.secret_fields())
    )


def _add_rollout(sub, settings: Settings) -> None:
    """``disk rollout``: its own flags, the request's and the service settings' (from their models)."""
    r = sub.add_parser("rollout", help="a closed-loop rollout on the embedded engine")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument(
        "--trace", default=None, metavar="FILE", help="write the trace of sample I (disk-algorithm.md schema)"
    )
    r.add_argument("--no-video", action="store_true", help="skip the video and the per-step figures")
    request = add_model_flags(
        r, RolloutRequest, ROLLOUT_REQUEST, required=("steps", "seed"), flags={"trace_sample": "--sample"}
    )
    service = add_model_flags(r, Settings, ROLLOUT_SETTINGS, defaults=settings)
    disk = add_model_flags(r.add_argument_group("DISK settings"), DiskConfig)
    r.set_defaults(handler=cmd_rollout, subparser=r, flags=(request, service, disk))


def _add_replay(sub) -> None:
    """``disk replay``: a trace and the calibration it was made with."""
    rp = sub.add_parser(
        "replay", help="replay a trace: re-derive every decision from its diffs (and its policy's signals)"
    )
    rp.add_argument("trace", metavar="FILE")
    rp.add_argument(
        "--calibration",
        metavar="FILE",
        default=None,
        help="policies fixed, teacache, magcache: the calibration the trace was made with (default: the one "
        "shipped for --model)",
    )
    rp.add_argument("--model", default="tiny", help="the model whose shipped calibration is meant (default: tiny)")
    rp.set_defaults(handler=cmd_replay, subparser=rp)


def _add_world(sub) -> None:
    """``disk world``: a scene of the synthetic world."""
    w = sub.add_parser("world", help="render a scene of the synthetic world")
    w.add_argument("--seed", type=int, required=True)
    w.add_argument("--out", required=True, metavar="DIR")
    w.add_argument("--frames", type=int, default=30)
    w.set_defaults(handler=cmd_world, subparser=w)


def _add_triton(sub) -> None:
    """``disk triton``: the bundled Triton server's addresses, models and logging."""
    t = sub.add_parser("triton", help="run the bundled Triton Inference Server on the model repository (CPU)")
    t.add_argument(
        "--model-repository",
        default=None,
        metavar="DIR",
        help="default: the checkout's model_repository/, or the one installed with the package",
    )
    t.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    t.add_argument("--http-port", type=int, default=8000)
    t.add_argument("--grpc-port", type=int, default=8001)
    t.add_argument("--metrics-port", type=int, default=8002)
    t.add_argument(
        "--model-config-name", default=None, metavar="NAME", help="configs/NAME.pbtxt of each model (cpu, gpu)"
    )
    t.add_argument("--model", choices=list(ROLLOUT_MODELS), default=None, help="sets DISK_MODEL for the models")
    t.add_argument("--checkpoint", default=None, metavar="PATH", help="sets DISK_CHECKPOINT for the models")
    t.add_argument("--log-verbose", type=int, default=0)
    t.set_defaults(handler=cmd_triton, subparser=t)


def _add_serve(sub, settings: Settings) -> None:
    """``disk serve``: a flag per service setting."""
    g = sub.add_parser("serve", help="run the HTTP gateway (embedded engine, or Triton with --triton-url)")
    service = add_model_flags(
        g,
        Settings,
        defaults=settings,
        flags={"triton_urls": "--triton-url", "api_keys": "--api-key"},
        triton_urls={"action": "append"},
        api_keys={"action": "append"},
    )
    g.set_defaults(handler=cmd_serve, subparser=g, flags=(service,))


def _add_delegated(sub) -> None:
    """The commands with parsers of their own (main hands them their arguments before this parser
    runs): listed here with their help, so that disk --help shows every command."""
    for name, (module, what) in DELEGATED.items():
        if not installed(module):
            what += f" (needs {RESEARCH_DISTRIBUTION}, not installed)"
        sub.add_parser(name, help=what, add_help=False)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``disk``: a subparser per command."""
    settings = get_settings()
    parser = argparse.ArgumentParser(
        prog="disk",
        description="DISK-Serve: dynamic inference skipping for driving world models",
        epilog="each command has its own --help",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"disk {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_rollout(sub, settings)
    _add_replay(sub)
    _add_world(sub)
    _add_triton(sub)
    _add_serve(sub, settings)
    _add_delegated(sub)
    return parser


# -- disk rollout ------------------------------------------------------------------------------
def rollout_inputs(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The service settings and the rollout request of the flags, validated by their models with
    the service's limits (the same validation as a request on either transport)."""
    request_flags, settings_flags, disk_flags = args.flags
    try:
        settings = Settings(**{**get_settings().model_dump(), **given(args, settings_flags)})
    except ValidationError as e:
        fail(parser, e, settings_flags)
    if settings.checkpoint is not None and not Path(settings.checkpoint).exists():
        parser.error(f"--checkpoint: no such file or folder: {settings.checkpoint}")
    if settings.model not in ROLLOUT_MODELS:
        parser.error(f"--model: must be one of {', '.join(ROLLOUT_MODELS)}, got {settings.model!r}")
    try:
        req = RolloutRequest.model_validate(
            {**given(args, request_flags), "trace": bool(args.trace), "disk": given(args, disk_flags, DiskConfig)},
            context=settings.request_limits(),
        )
    except ValidationError as e:
        fail(parser, e, request_flags, disk_flags, model=DiskConfig)
    return settings, req


def cmd_rollout(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    settings, req = rollout_inputs(parser, args)
    import asyncio

    import torch

    from .models import load_world_model
    from .orchestration import build_trace, write_trace
    from .service import RolloutService
    from .service_rules import InvalidRequest

    if settings.threads:
        torch.set_num_threads(settings.threads)
    try:
        loaded = load_world_model(settings.model, settings.checkpoint, settings.device, settings.weight_seed)
    except ValueError as e:
        parser.error(f"--checkpoint: {e}" if settings.checkpoint else str(e))
    if loaded.random_weights:
        print(
            f"WARNING: no trained weights for model '{settings.model}' (no --checkpoint, none packaged): "
            f"using random weights ({loaded.source}); frames and poses are not meaningful",
            file=sys.stderr,
        )
    service = RolloutService(loaded.model, settings=settings)
    to_flag = namer(*args.flags, model=DiskConfig)
    try:
        state = service.prepare(req)
    except InvalidRequest as e:
        field, sep, rest = str(e).partition(": ")
        parser.error(f"{to_flag(field)}{sep}{rest}")
    from tqdm import tqdm

    async def run() -> list:
        out = []
        # progress on stderr, off when it is not a terminal (disable=None)
        with tqdm(
            total=req.steps, desc="rollout", unit="step", file=sys.stderr, disable=None, dynamic_ncols=True
        ) as bar:
            async for result in service.astream(req, state):
                out.append(result)
                bar.update(1)
        return out

    results = asyncio.run(run())

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = write_outputs(out, req, settings, loaded, service.scenes(req), results, video=not args.no_video)
    if args.trace:
        write_trace(build_trace(req.disk, results, req.trace_sample), args.trace)
    print(human_summary(summary))
    print(peak_memory(torch.device(settings.device)))
    print(f"wrote {out}/" + (f" and {args.trace}" if args.trace else ""))
    return 0


def write_outputs(
    out: Path, req: RolloutRequest, settings: Settings, loaded, scenes, results, video: bool = True
) -> dict:
    """The files of ``disk rollout`` for sample ``req.trace_sample``; returns the summary."""
    import numpy as np

    from disk_client.outputs import evaluation_summary, write_rollout_files

    from .orchestration.controller import gate_force
    from .orchestration.trace import step_entry

    i, config = req.trace_sample, req.disk
    entries = []
    for r in results:
        e = step_entry(r, i)
        e["gate"] = r.gate
        force = gate_force(r.gate, r.records["trajectory"])
        e["gate_steps"] = [] if force is None else np.flatnonzero(force[:, i].numpy()).tolist()
        entries.append(e)
    summary = {
        "model": settings.model,
        "weights": loaded.source,
        "random_weights": loaded.random_weights,
        "config": config.trace_config(),
        "rollout_steps": len(results),
        "batch": results[0].batch,
        "seeds": [req.seed + b for b in range(results[0].batch)],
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
        out,
        i,
        np.stack([r.frames[i].numpy() for r in results]),
        np.stack([r.trajectory[i].numpy() for r in results]),
        entries,
        summary,
        truth=truth,
        video=video,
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
    from .orchestration.calibration import load_calibration

    try:
        trace = json.loads(Path(args.trace).read_text())
        calibration = None
        if trace.get("config", {}).get("policy") in CALIBRATED_POLICIES:
            calibration = load_calibration(args.model, args.calibration)
        report = replay_trace(trace, calibration)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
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
        model_repository=repo,
        host=args.host,
        http_port=args.http_port,
        grpc_port=args.grpc_port,
        metrics_port=args.metrics_port,
        model_config_name=args.model_config_name,
        log_verbose=args.log_verbose,
        env=env,
        log_file=Path(st.triton_log_file) if st.triton_log_file else None,
        trace=trace,
    )
    return serve_forever(server)


# subcommands with their own argument parsers: the module whose main takes their arguments, and
# their line in disk --help
DELEGATED = {
    "eval": ("disk.evaluation.runner", "the evaluation: step policies against full compute on held-out scenes"),
    "calibrate": ("disk.evaluation.calibrate", "the calibration of the calibrated step policies"),
    "eval-policies": ("disk.evaluation.policies", "the step policies compared on held-out scenes"),
    "train": ("disk.training.train", "train the tiny model on the synthetic world"),
    "convert-epona": ("disk.models.epona.convert", "Epona's released weights into a checkpoint"),
    "train-codec": ("disk.training.codec", "train the frame codec on world frames"),
    "train-traj": ("disk.training.traj_finetune", "fine-tune TrajDiT alone on frozen MST features"),
}


# the subpackages of the distribution disk-research (research/pyproject.toml), not of disk-serve's wheel
RESEARCH_DISTRIBUTION = "disk-research"
RESEARCH_PACKAGES = ("disk.training", "disk.evaluation", "disk.bench")


def installed(module: str) -> bool:
    """Whether a delegated command's module is there: disk-research's are only where it is installed
    (or in a checkout); its package is looked up, not imported."""
    import importlib.util

    package = next((p for p in RESEARCH_PACKAGES if module == p or module.startswith(p + ".")), None)
    return package is None or importlib.util.find_spec(package) is not None


def cmd_serve(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .gateway.server import build_app, run

    (flags,) = args.flags
    update = given(args, flags)
    for key in ("triton_urls", "api_keys"):  # repeatable flags, each a comma-separated setting
        if key in update:
            update[key] = ",".join(update[key])
    try:
        settings = Settings(**{**get_settings().model_dump(), **update})
    except ValidationError as e:
        fail(parser, e, flags)
    if settings.checkpoint is not None and not Path(settings.checkpoint).exists():
        parser.error(f"--checkpoint: no such file or folder: {settings.checkpoint}")
    if settings.resolved_backend == "triton" and not (settings.triton_url_list or settings.triton_dns):
        parser.error("--triton-url: the triton backend needs at least one address (or --triton-dns)")
    try:
        app = build_app(settings)
    except ValueError as e:
        parser.error(str(e))
    run(app, settings)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATED:
        import importlib

        module = DELEGATED[argv[0]][0]
        if not installed(module):
            print(
                f"disk {argv[0]}: the training, evaluation and benchmark code is the distribution "
                f"{RESEARCH_DISTRIBUTION}, which is not installed here: pip install ./research (in a "
                "DISK-Serve checkout), or its wheel (make wheels)",
                file=sys.stderr,
            )
            return 2
        return importlib.import_module(module).main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.handler(args.subparser, args)


if __name__ == "__main__":
    sys.exit(main())
