"""``disk-client rollout --url URL ... --out DIR``: a rollout through the HTTP gateway (or straight
from Triton with ``--triton``), writing the same files as ``disk rollout``. Its request flags and
DISK settings are derived from the wire models (:mod:`disk_client.flags`), its retry flags (through
the gateway: ``--attempts``, ``--deadline``) from :class:`~disk_client.gateway.RetryPolicy`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any, cast

import numpy as np
from pydantic import ValidationError

from .errors import describe_validation_error
from .flags import add_model_flags, given, namer
from .protocol import DiskConfig, RolloutRequest, StepTrace
from .step import Step

# the request fields the command takes (trace and trace_sample are its own: --sample)
REQUEST = ("steps", "seed", "batch", "scenario_seed", "scenario", "session_id", "start_step", "trace_sample")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .gateway import RetryPolicy

    p = argparse.ArgumentParser(prog="disk-client")
    p.add_argument("--version", action="version", version=f"disk-client {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="stream a rollout and write its files")
    r.add_argument("--url", required=True, help="gateway URL (http://host:8080) or, with --triton, host:8001")
    r.add_argument("--triton", action="store_true", help="talk gRPC to Triton's disk_rollout directly")
    r.add_argument("--api-key", default=None, help="the gateway's API key (Authorization: Bearer)")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--no-video", action="store_true", help="skip the video and the per-step figures")
    request = add_model_flags(r, RolloutRequest, REQUEST, required=("steps",), flags={"trace_sample": "--sample"})
    disk = add_model_flags(r.add_argument_group("DISK settings"), DiskConfig)
    retries = r.add_argument_group(
        "retries after a busy (429) or unavailable (503) answer or a failed connection (not --triton)"
    )
    retry = add_model_flags(retries, RetryPolicy, ("attempts", "deadline_s"), flags={"deadline_s": "--deadline"})
    r.set_defaults(flags=(request, disk, retry))
    return p


def record(steps: Iterable[Step], sample: int) -> dict:
    """The one loop over a streamed rollout: sample ``sample``'s frames, trajectories and trace
    entries, every sample's evaluations, the timings and the trace config."""
    frames: list[np.ndarray] = []
    trajs: list[np.ndarray] = []
    entries: list[dict[str, Any]] = []
    evals: dict[str, list[Any]] = {"trajectory": [], "vision": []}
    timings: dict[str, list[Any]] = {}
    config: dict[str, Any] | None = None
    for s in steps:
        frames.append(s.frames[sample])
        trajs.append(s.trajectory[sample])
        trace = cast(StepTrace, s.trace)  # the rollout was asked for traces
        config = trace.config
        entries.append({**trace.step, "gate": config["gate"]})
        for b in evals:
            evals[b].append(s.event.evaluations[b])
        for k, v in s.event.timings.items():
            timings.setdefault(k, []).append(v)
    return {
        "frames": frames,
        "trajectories": trajs,
        "entries": entries,
        "evaluations": evals,
        "timings": timings,
        "config": config,
    }


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    request_flags, disk_flags, retry_flags = a.flags
    fields = given(a, request_flags)
    disk = given(a, disk_flags, DiskConfig)
    body = {**fields, "trace": True, "disk": disk}
    from .gateway import GatewayClient, GatewayError, RetryPolicy

    try:  # the wire's own validation, before anything is sent (the server checks its tighter limits)
        RolloutRequest.model_validate(body)
        retry = RetryPolicy(**given(a, retry_flags))
    except ValidationError as e:
        to_flag = namer(request_flags, disk_flags, retry_flags, model=DiskConfig)
        p.error(describe_validation_error(e, flat=True, name=to_flag))

    def retrying(err: GatewayError, pause: float) -> None:
        print(f"disk-client: {err}; attempt {err.attempts + 1} of {retry.attempts} in {pause:.1f} s", file=sys.stderr)

    sample = body.get("trace_sample", 0)
    try:
        if a.triton:
            from .triton import stream_rollout

            rec = record(stream_rollout(a.url, {**fields, "trace": True, **disk}), sample)
        else:
            with GatewayClient(a.url, api_key=a.api_key, retry=retry, on_retry=retrying) as c:
                rec = record(c.stream_rollout(**body), sample)
    except Exception as e:  # noqa: BLE001 - one clear line for the user
        print(f"disk-client: {e}", file=sys.stderr)
        return 1
    if not rec["frames"]:
        print("disk-client: the rollout returned no steps", file=sys.stderr)
        return 1
    from .outputs import evaluation_summary, write_rollout_files

    config = rec["config"]
    summary = {
        "url": a.url,
        "config": config,
        "rollout_steps": len(rec["frames"]),
        "batch": body.get("batch", 1),
        **evaluation_summary(config["diffusion_steps"], rec["evaluations"], rec["timings"]),
    }
    write_rollout_files(
        Path(a.out),
        sample,
        np.stack(rec["frames"]),
        np.stack(rec["trajectories"]),
        rec["entries"],
        summary,
        video=not a.no_video,
    )
    ev = summary["mean_evaluations_per_step"]
    print(
        f"{len(rec['frames'])} rollout steps: TrajDiT {ev['trajectory']:.1f}, VisDiT {ev['vision']:.1f} evaluations "
        f"per step (K={config['diffusion_steps']}); wrote {a.out}/"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
