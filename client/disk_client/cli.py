"""``disk-client rollout --url URL ... --out DIR``: a rollout through the HTTP gateway (or straight
from Triton with ``--triton``), writing the same files as ``disk rollout``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="disk-client")
    from . import __version__

    p.add_argument("--version", action="version", version=f"disk-client {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="stream a rollout and write its files")
    r.add_argument("--url", required=True, help="gateway URL (http://host:8080) or, with --triton, host:8001")
    r.add_argument("--triton", action="store_true", help="talk gRPC to Triton's disk_rollout directly")
    r.add_argument("--api-key", default=None)
    r.add_argument("--steps", type=int, required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--scenario-seed", type=int, default=None)
    r.add_argument("--scenario", default=None, help="a scenario preset (GET /v1/scenarios lists them)")
    r.add_argument("--batch", type=int, default=1)
    r.add_argument("--sample", type=int, default=0)
    r.add_argument("--session-id", default=None)
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--no-video", action="store_true")
    for flag, typ in (("--policy", str), ("--reuse", str), ("--diffusion-steps", int), ("--theta", float),
                      ("--warmup", int), ("--max-skips", int), ("--eps", float), ("--gamma", float),
                      ("--lambda", float), ("--gate", str), ("--uniform-steps", int)):
        r.add_argument(flag, type=typ, default=None, dest=flag[2:].replace("-", "_"))
    a = p.parse_args(argv)
    if not 0 <= a.sample < a.batch:
        p.error(f"--sample must be in [0, {a.batch - 1}], got {a.sample}")
    disk = {k: getattr(a, k) for k in ("policy", "reuse", "diffusion_steps", "theta", "warmup", "max_skips",
                                       "eps", "gamma", "lambda", "gate", "uniform_steps") if getattr(a, k) is not None}
    request = {"steps": a.steps, "seed": a.seed, "batch": a.batch, "trace": True, "trace_sample": a.sample}
    if a.scenario_seed is not None:
        request["scenario_seed"] = a.scenario_seed
    if a.scenario:
        request["scenario"] = a.scenario
    if a.session_id:
        request["session_id"] = a.session_id
    frames, trajs, entries, evals, timings = [], [], [], {"trajectory": [], "vision": []}, {}
    try:
        if a.triton:
            from .triton import stream_rollout

            for s in stream_rollout(a.url, {**request, **disk}):
                frames.append(s.frames[a.sample]); trajs.append(s.trajectory[a.sample])
                entries.append({**s.trace["step"], "gate": s.trace["config"]["gate"]})
                for b in evals:
                    evals[b].append(s.info["evaluations"][b])
                for k, v in s.info["timings"].items():
                    timings.setdefault(k, []).append(v)
                config = s.trace["config"]
        else:
            from .gateway import GatewayClient

            with GatewayClient(a.url, api_key=a.api_key) as c:
                for s in c.stream_rollout(**request, disk=disk):
                    frames.append(s.frames[a.sample]); trajs.append(s.poses[a.sample])
                    trace = s.raw["trace"]
                    entries.append({**trace["step"], "gate": trace["config"]["gate"]})
                    for b in evals:
                        evals[b].append(s.evaluations[b])
                    for k, v in s.raw["timings"].items():
                        timings.setdefault(k, []).append(v)
                    config = trace["config"]
    except Exception as e:  # noqa: BLE001 - one clear line for the user
        print(f"disk-client: {e}", file=sys.stderr)
        return 1
    if not frames:
        print("disk-client: the rollout returned no steps", file=sys.stderr)
        return 1
    from disk.outputs import evaluation_summary, write_rollout_files

    summary = {"url": a.url, "config": config, "rollout_steps": len(frames), "batch": a.batch,
               **evaluation_summary(config["diffusion_steps"], evals, timings)}
    write_rollout_files(Path(a.out), a.sample, np.stack(frames), np.stack(trajs), entries, summary, video=not a.no_video)
    ev = summary["mean_evaluations_per_step"]
    print(f"{len(frames)} rollout steps: TrajDiT {ev['trajectory']:.1f}, VisDiT {ev['vision']:.1f} evaluations per step "
          f"(K={config['diffusion_steps']}); wrote {a.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
