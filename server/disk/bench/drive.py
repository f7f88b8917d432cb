"""Driving sessions over the gateway's WebSocket ``/v1/drive``: what a driven step costs against a step
of a streamed rollout, and many interactive sessions on one gateway, in one run.

One gateway (``disk serve``, embedded backend, the tiny model by default) runs in a child process, as
``loadtest/run.py`` starts it; the clients run in this process, on the same machine. Same policy (the
DISK defaults) and K everywhere.

- *Cost of a driven step*: per round, a session drives ``steps`` steps with a constant-velocity plan
  (the last executed motion repeated, :func:`disk_client.geometry.integrate_deltas`) with
  predict_trajectory on, another with it off, and a rollout of ``steps`` steps is streamed through
  ``POST /v1/rollouts`` (SSE), all three with the round's seed, in an order that rotates from round
  to round. A driven step's time: from its plan sent to its frame received; a streamed step's: between
  successive frame events (the first from the request). The ratio of the medians, driven over
  streamed, with a 95% bootstrap interval over the rounds (paired: a replicate resamples rounds and
  pools their steps on both sides).
- *Concurrent sessions*: ``sessions`` asyncio clients open a session each at once and drive
  ``session_steps`` steps with a constant-velocity plan (their steps batched by the engine), then
  close it: completed steps, errors by status, throughput (completed steps over the wall time from
  the first connect to the last close), p50 and p95 of the step latency.

- *Through Triton* (``--triton``): the cost of a step again, with the gateway in front of one Triton
  server (its CPU configuration, ``configs/cpu.pbtxt``, for the tiny model): driven steps are
  sequences of ``disk_drive``, the streamed rollout ``disk_rollout``'s stream. The ratio driven over
  streamed through Triton (paired, as above), and driven through Triton over streamed on the
  embedded engine (the medians of the two parts).

``python -m disk.bench.drive --out BENCHMARKS.md [--quick] [--triton]`` (``make bench`` runs it with
``--triton``) writes its section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

SECTION = "drive"
TARGET_RATIO = 1.1  # a driven step at most 1.1x a streamed rollout step
TARGET_TRITON = 1.2  # through Triton: at most 1.2x
PATHS = ("driven, predict_trajectory on", "driven, predict_trajectory off", "streamed rollout")
STREAMED = PATHS[2]
# the first scene of the validation split (seeds from 1 000 000 on were never trained on)
SEED = 1_000_001
FULL = {"rounds": 4, "steps": 6, "sessions": 32, "session_steps": 3}
QUICK = {"rounds": 2, "steps": 2, "sessions": 4, "session_steps": 2}
TRANSPORT = "transport"  # an error without a status: the connection failed or closed


class Refused(Exception):
    """The gateway answered an ``error`` (its status and kind), or no answer of the kind expected."""

    def __init__(self, status: int | None, kind: str, message: str) -> None:
        super().__init__(f"{status} {kind}: {message}")
        self.status, self.kind = status, kind


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GatewayProcess:
    """``disk serve`` (embedded backend) on a free loopback port in a child process for the duration of a
    ``with`` block; its log lines go to ``log``. ``env``: further settings (``DISK_*``)."""

    def __init__(self, model: str, log: Path, env: dict[str, str] | None = None) -> None:
        self.model, self.log, self.extra_env = model, log, dict(env or {})
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}/v1/drive"
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> GatewayProcess:
        from disk_client.gateway import GatewayClient

        env = {**os.environ, "DISK_MODEL": self.model, **self.extra_env}
        args = [sys.executable, "-m", "disk.cli", "serve", "--port", str(self.port), "--model", self.model]
        with open(self.log, "w") as err:
            self.process = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=err)
        process = self.process
        with GatewayClient(self.url, timeout=5) as client:
            if client.wait_ready(300, alive=lambda: process.poll() is None):
                return self
        self.__exit__()
        tail = self.log.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"the gateway did not become ready; its log ends:\n{tail}")

    def __exit__(self, *exc: object) -> None:
        if self.process is None:
            return
        self.process.terminate()
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(10)


def constant_velocity(motion: list[float], traj_len: int) -> list[list[float]]:
    """The plan that repeats ``motion`` (one frame-to-frame motion [x m, y m, yaw deg]) ``traj_len``
    times: its poses relative to the current frame, cumulative."""
    from disk_client.geometry import integrate_deltas

    return np.asarray(integrate_deltas(np.tile(np.asarray(motion, dtype=np.float64), (traj_len, 1)))).tolist()


def answer(text: str | bytes, expected: str) -> dict:
    """A message of the gateway, which must be of type ``expected`` (Refused otherwise)."""
    msg = json.loads(text)
    if msg.get("type") == "error":
        err = msg.get("error", {})
        raise Refused(msg.get("status"), err.get("kind", "?"), err.get("message", ""))
    if msg.get("type") != expected:
        raise Refused(None, "protocol", f"expected {expected!r}, got {msg.get('type')!r}")
    return msg


def open_message(seed: int, k: int, predict: bool) -> str:
    return json.dumps({"type": "open", "seed": seed, "predict_trajectory": predict, "disk": {"diffusion_steps": k}})


def step_record(event: dict, seconds: float) -> dict:
    """A step's time and what its frame event says of it (the engine's own time, the evaluations)."""
    evals = event.get("evaluations", {})
    return {
        "s": seconds,
        "engine_s": event.get("timings", {}).get("total_s"),
        "trajectory": sum(evals.get("trajectory", [0])),
        "vision": sum(evals.get("vision", [0])),
    }


def drive_steps(ws_url: str, seed: int, steps: int, k: int, predict: bool) -> list[dict]:
    """One session of ``steps`` driven steps with a constant-velocity plan; each step's record (its time
    from the plan sent to the frame received)."""
    from websockets.sync.client import connect

    out = []
    with connect(ws_url, max_size=None, open_timeout=60) as ws:
        ws.send(open_message(seed, k, predict))
        opened = answer(ws.recv(timeout=600), "opened")
        plan = json.dumps({"type": "step", "plan": constant_velocity(opened["motion"], opened["traj_len"])})
        for _ in range(steps):
            t0 = time.perf_counter()
            ws.send(plan)
            text = ws.recv(timeout=600)
            dt = time.perf_counter() - t0
            out.append(step_record(answer(text, "frame"), dt))
        ws.send(json.dumps({"type": "close"}))
        answer(ws.recv(timeout=600), "closed")
    return out


def stream_steps(url: str, seed: int, steps: int, k: int) -> list[dict]:
    """One rollout of ``steps`` steps streamed through ``POST /v1/rollouts`` (SSE); each step's record
    (the time since the frame event before it, the first's since the request)."""
    import httpx

    body = {"steps": steps, "seed": seed, "stream": True, "disk": {"diffusion_steps": k}}
    out = []
    with httpx.Client(base_url=url, timeout=600) as client:
        t0 = time.perf_counter()
        with client.stream("POST", "/v1/rollouts", json=body, headers={"Accept": "text/event-stream"}) as r:
            if r.status_code != 200:
                r.read()
                raise Refused(r.status_code, "http", r.text[:300])
            event = "message"
            for line in r.iter_lines():
                if line.startswith("event:"):
                    event = line.partition(":")[2].strip()
                elif line.startswith("data:"):
                    if event == "frame":
                        now = time.perf_counter()
                        out.append(step_record(json.loads(line.partition(":")[2]), now - t0))
                        t0 = now
                    elif event == "error":
                        raise Refused(None, "midway", line[:300])
                elif not line:
                    event = "message"
    if len(out) != steps:
        raise Refused(None, "protocol", f"{len(out)} frame events, expected {steps}")
    return out


def cost(gateway: GatewayProcess, rounds: int, steps: int, k: int) -> dict:
    """Part (a): each round's step records per path (``rounds[path][r]``), the paths interleaved."""
    runs = {
        PATHS[0]: lambda seed, n: drive_steps(gateway.ws_url, seed, n, k, True),
        PATHS[1]: lambda seed, n: drive_steps(gateway.ws_url, seed, n, k, False),
        STREAMED: lambda seed, n: stream_steps(gateway.url, seed, n, k),
    }
    for path in PATHS:  # warm-up: one unmeasured step of each path (the gateway's first torch calls)
        runs[path](SEED, 1)
    by_path: dict[str, list[list[dict]]] = {path: [] for path in PATHS}
    for r in range(rounds):
        order = PATHS[r % len(PATHS) :] + PATHS[: r % len(PATHS)]
        for path in order:
            by_path[path].append(runs[path](SEED + r, steps))
            median = np.median([s["s"] for s in by_path[path][-1]])
            print(f"round {r + 1}/{rounds}, {path}: median {median:.3f} s / step", file=sys.stderr, flush=True)
    return by_path


async def session(ws_url: str, seed: int, steps: int, k: int, go: asyncio.Event) -> dict:
    """Part (b): one interactive session (open, ``steps`` steps, close) once ``go`` is set."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, WebSocketException

    rec: dict[str, Any] = {"open_s": None, "steps_s": [], "error": None}
    await go.wait()
    try:
        async with connect(ws_url, max_size=None, open_timeout=120) as ws:
            t0 = time.perf_counter()
            try:
                await ws.send(open_message(seed, k, True))
            except ConnectionClosed:
                pass  # a full gateway answers the connection at once and closes it: its answer is waiting
            opened = answer(await ws.recv(), "opened")
            rec["open_s"] = time.perf_counter() - t0
            plan = json.dumps({"type": "step", "plan": constant_velocity(opened["motion"], opened["traj_len"])})
            for _ in range(steps):
                t0 = time.perf_counter()
                await ws.send(plan)
                text = await ws.recv()
                dt = time.perf_counter() - t0
                answer(text, "frame")
                rec["steps_s"].append(dt)
            await ws.send(json.dumps({"type": "close"}))
            answer(await ws.recv(), "closed")
    except Refused as e:
        rec["error"] = {"status": e.status if e.status is not None else e.kind, "kind": e.kind}
    except (OSError, WebSocketException, asyncio.TimeoutError) as e:
        rec["error"] = {"status": TRANSPORT, "kind": type(e).__name__}
    return rec


def concurrent(gateway: GatewayProcess, sessions: int, steps: int, k: int) -> dict:
    """Part (b): ``sessions`` sessions at once; their records and the wall time."""

    async def all_of() -> tuple[list[dict], float]:
        go = asyncio.Event()
        tasks = [asyncio.create_task(session(gateway.ws_url, SEED + 100 + i, steps, k, go)) for i in range(sessions)]
        await asyncio.sleep(0)  # every task waits on go
        t0 = time.perf_counter()
        go.set()
        records = await asyncio.gather(*tasks)
        return list(records), time.perf_counter() - t0

    records, wall = asyncio.run(all_of())
    done = sum(len(r["steps_s"]) for r in records)
    print(f"{sessions} concurrent sessions: {done} steps in {wall:.1f} s", file=sys.stderr, flush=True)
    return {"records": records, "wall_s": wall}


def run(
    model: str = "tiny",
    k: int = 100,
    rounds: int = FULL["rounds"],
    steps: int = FULL["steps"],
    sessions: int = FULL["sessions"],
    session_steps: int = FULL["session_steps"],
    max_drive_connections: int | None = None,
    triton: bool = False,
) -> dict:
    from ..settings import Settings
    from .report import cpu_counters, steal_share

    cap = max_drive_connections or int(Settings.model_fields["max_drive_connections"].default)
    env = {"DISK_MAX_DRIVE_CONNECTIONS": str(cap)}
    res: dict[str, Any] = {
        "model": model,
        "k": k,
        "rounds": rounds,
        "steps": steps,
        "sessions": sessions,
        "session_steps": session_steps,
        "max_drive_connections": cap,
        "triton": triton,
    }
    counters = cpu_counters()
    with tempfile.TemporaryDirectory(prefix="disk-bench-drive-") as tmp:
        with GatewayProcess(model, Path(tmp) / "gateway.log", env) as gateway:
            t0 = time.perf_counter()
            res["cost"] = cost(gateway, rounds, steps, k)
            t1 = time.perf_counter()
            res["concurrent"] = concurrent(gateway, sessions, session_steps, k)
            res["parts_s"] = [t1 - t0, time.perf_counter() - t1]
        if triton:
            from ..triton.launcher import TritonServer

            t2 = time.perf_counter()
            config = "cpu" if model == "tiny" else None  # the tiny model's CPU configuration (warmed up)
            server = TritonServer.on_free_ports(
                env={"DISK_MODEL": model}, model_config_name=config, log_file=Path(tmp) / "triton.log"
            )
            with server:
                via = {"DISK_BACKEND": "triton", "DISK_TRITON_URLS": server.grpc_url, **env}
                with GatewayProcess(model, Path(tmp) / "gateway-triton.log", via) as gateway:
                    res["triton_cost"] = cost(gateway, rounds, steps, k)
            res["parts_s"].append(time.perf_counter() - t2)
    res["steal"] = steal_share(counters, cpu_counters())
    return res


# -- the figures --------------------------------------------------------------------------------
def pooled(rounds: list[list[dict]], key: str = "s") -> list[float]:
    return [float(s[key]) for r in rounds for s in r if s.get(key) is not None]


def ratio(cost_res: dict, path: str, against: dict | None = None):
    """The median step time of ``path`` over the streamed one, with its bootstrap interval over the
    rounds (an :class:`~disk.evaluation.stats.Estimate`; its interval NaN with one round)."""
    import math

    from ..evaluation.stats import Estimate, bootstrap

    a, b = cost_res[path], (cost_res if against is None else against)[STREAMED]
    if against is not None:  # another run's streamed steps: the ratio of the medians, no pairing
        return Estimate(float(np.median(pooled(a)) / np.median(pooled(b))), math.nan, math.nan, n=len(a))

    def stat(idx: np.ndarray) -> float:
        rows = [int(i) for i in idx]
        return float(np.median(pooled([a[i] for i in rows])) / np.median(pooled([b[i] for i in rows])))

    units = np.arange(len(a), dtype=np.float64)
    if len(a) < 2:
        value = stat(units)
        return Estimate(value, math.nan, math.nan, n=len(a))
    return bootstrap(stat, units)


def concurrency_figures(c: dict, cap: int) -> dict:
    records = c["records"]
    steps = [s for r in records for s in r["steps_s"]]
    opens = [r["open_s"] for r in records if r["open_s"] is not None]
    errors = Counter(str(r["error"]["status"]) for r in records if r["error"] is not None)
    refused = errors.get("429", 0)
    other = sum(n for status, n in errors.items() if status != "429")

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    return {
        "completed": len(steps),
        "sessions_done": sum(1 for r in records if r["error"] is None),
        "errors": dict(sorted(errors.items())),
        "throughput": len(steps) / c["wall_s"] if c["wall_s"] > 0 else float("nan"),
        "p50": pct(steps, 50),
        "p95": pct(steps, 95),
        "open_p50": pct(opens, 50),
        "wall_s": c["wall_s"],
        # 429s only as many as the cap leaves sessions without a connection, and no other error
        "holds": other == 0 and refused <= max(0, len(records) - cap),
    }


def cost_table(cost_res: dict) -> list[str]:
    """The table of a cost-of-a-step part (its ratios over its own streamed rollout)."""
    lines = [
        "| path | steps measured | median s / step | p95 s / step | median engine s / step | round medians (s) | "
        "TrajDiT / VisDiT evals per step | ratio to streamed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in PATHS:
        rounds = cost_res[path]
        times = pooled(rounds)
        engine = pooled(rounds, "engine_s")
        medians = ", ".join(f"{np.median(pooled([r])):.3f}" for r in rounds)
        evals = (
            f"{np.mean(pooled(rounds, 'trajectory')):.1f} / {np.mean(pooled(rounds, 'vision')):.1f}" if times else "-"
        )
        rel = "1.00x" if path == STREAMED else f"{ratio(cost_res, path).fmt(2, 'x')}"
        lines.append(
            f"| {path} | {len(times)} | {np.median(times):.3f} | {np.percentile(times, 95):.3f} | "
            f"{np.median(engine) if engine else float('nan'):.3f} | {medians} | {evals} | {rel} |"
        )
    return lines


def _cost_part(res: dict, meta: dict) -> list[str]:
    """The section's heading, provenance and cost-of-a-step part on the embedded engine."""
    from ..reporting import provenance
    from .report import fmt_steal

    return [
        f"<!-- bench:{SECTION}:start -->",
        "## Closed-loop driving over WebSocket (`make bench`: `python -m disk.bench.drive`)",
        "",
        *provenance(meta["command"], meta),
        f"- steal: {fmt_steal(res.get('steal'))}",
        "",
        f"One gateway (`disk serve`, embedded batched engine at its default threads, model {res['model']}) in a "
        f"child process; the clients in the bench's process on the same machine. Policy disk (defaults), K = "
        f"{res['k']}, constant-velocity plans (the last executed motion repeated). Cost of a step: "
        f"{res['rounds']} rounds, each of {res['steps']} driven steps with predict_trajectory on, {res['steps']} "
        f"with it off and a streamed rollout of {res['steps']} steps, the same seed, in an order rotating from "
        "round to round (one unmeasured step of each before). A driven step: from its plan sent to its frame "
        "received over `/v1/drive`; a streamed step: between successive SSE frame events of `POST /v1/rollouts` "
        "(the first from the request). Engine s / step: the step's own `timings.total_s` in its event. Ratio: "
        "median over the streamed median, with its 95% bootstrap interval over the rounds (paired: a replicate "
        "resamples rounds and pools their steps on both sides).",
        "",
        *cost_table(res["cost"]),
    ]


def _concurrency_part(res: dict, c: dict, errors: str) -> list[str]:
    """The concurrent-sessions part: what was run and its table."""
    return [
        "",
        f"Concurrent sessions: {res['sessions']} asyncio WebSocket clients on one gateway (max_drive_connections "
        f"{res['max_drive_connections']}), released at once; each opens a session (predict_trajectory on), drives "
        f"{res['session_steps']} steps with a constant-velocity plan and closes it. Throughput: completed steps over "
        "the wall time from the first connect to the last close (the opens included); latency: a step's plan sent to "
        "its frame received; errors by status (`transport`: the connection failed without an answer; `protocol`: an "
        "answer of another type).",
        "",
        "| sessions | steps per session | completed steps | sessions completed | errors by status | steps / s | "
        "p50 s / step | p95 s / step | p50 open s | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {res['sessions']} | {res['session_steps']} | {c['completed']} | {c['sessions_done']}/{res['sessions']} | "
        f"{errors} | {c['throughput']:.2f} | {c['p50']:.3f} | {c['p95']:.3f} | {c['open_p50']:.3f} | "
        f"{c['wall_s']:.1f} |",
        "",
    ]


def _triton_part(res: dict, triton: dict) -> list[str]:
    """The cost-of-a-step part through Triton."""
    return [
        "Through Triton: the cost of a step again, with a second gateway (`disk serve`, backend triton) in front "
        f"of one Triton server ({'configs/cpu.pbtxt' if res['model'] == 'tiny' else 'config.pbtxt'}, model "
        f"{res['model']}) on the same machine, after the parts above: driven steps are sequences of `disk_drive`, "
        "the streamed rollout `disk_rollout`'s stream. Ratio: over the streamed rollout through Triton (paired "
        "over rounds, as above).",
        "",
        *cost_table(triton),
        "",
    ]


def _targets(res: dict, c: dict, errors: str) -> list[str]:
    """The targets, each met or not, and the section's end."""
    cost_res, triton, cap = res["cost"], res.get("triton_cost"), res["max_drive_connections"]
    took = " and ".join(f"{t:.0f} s" for t in res["parts_s"])
    lines = [f"The parts took {took} (the warm-up and, through Triton, the server's start included).", ""]
    lines += ["Targets:", ""]
    for path in PATHS[:2]:
        est = ratio(cost_res, path)
        spans = "" if np.isnan(est.lo) or not (est.lo <= TARGET_RATIO <= est.hi) else ", the interval spans it"
        lines.append(
            f"- {path}: a driven step {est.fmt(2, 'x')} a streamed rollout step (target <= {TARGET_RATIO}x: "
            f"{'met' if est.value <= TARGET_RATIO else 'NOT met'}{spans})"
        )
    if triton is not None:
        for path in PATHS[:2]:
            est, emb = ratio(triton, path), ratio(triton, path, against=cost_res)
            spans = "" if np.isnan(est.lo) or not (est.lo <= TARGET_TRITON <= est.hi) else ", the interval spans it"
            lines.append(
                f"- through Triton, {path}: a driven step {est.fmt(2, 'x')} a streamed rollout step through Triton "
                f"(target <= {TARGET_TRITON}x: {'met' if est.value <= TARGET_TRITON else 'NOT met'}{spans}); "
                f"{emb.value:.2f}x a streamed rollout step on the embedded engine (medians of the two parts)"
            )
    expected = max(0, res["sessions"] - cap)
    lines += [
        f"- {res['sessions']} concurrent sessions: 0 errors other than the configured 429s (at most {expected} "
        f"with max_drive_connections {cap}): {'holds' if c['holds'] else 'does NOT hold'} (errors: {errors})",
        "",
        f"<!-- bench:{SECTION}:end -->",
        "",
    ]
    return lines


def render(res: dict, meta: dict) -> str:
    """The section of BENCHMARKS.md of a run's results ``res`` (``meta``: its command and provenance)."""
    c = concurrency_figures(res["concurrent"], res["max_drive_connections"])
    errors = ", ".join(f"{status}: {n}" for status, n in c["errors"].items()) or "none"
    lines = _cost_part(res, meta) + _concurrency_part(res, c, errors)
    triton = res.get("triton_cost")
    if triton is not None:
        lines += _triton_part(res, triton)
    return "\n".join(lines + _targets(res, c, errors))


def main(argv: list[str] | None = None) -> int:
    from ..reporting import stamp, write_section

    p = argparse.ArgumentParser(prog="python -m disk.bench.drive", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="BENCHMARKS.md")
    p.add_argument("--quick", action="store_true", help=f"few steps and sessions ({QUICK})")
    p.add_argument("--model", choices=["tiny", "analytic"], default="tiny")
    p.add_argument("--k", type=int, default=100, help="diffusion steps K")
    p.add_argument("--rounds", type=int, default=None, help=f"rounds of the cost measurement ({FULL['rounds']})")
    p.add_argument("--steps", type=int, default=None, help=f"steps per path and round ({FULL['steps']})")
    p.add_argument("--sessions", type=int, default=None, help=f"concurrent sessions ({FULL['sessions']})")
    p.add_argument("--session-steps", type=int, default=None, help=f"steps per session ({FULL['session_steps']})")
    p.add_argument(
        "--max-drive-connections",
        type=int,
        default=None,
        help="the gateway's max_drive_connections (default: its own default); sessions past it are refused 429",
    )
    p.add_argument("--triton", action="store_true", help="also the cost of a step through a Triton server")
    p.add_argument("--json", default=None, metavar="PATH", help="also the raw records, as JSON")
    p.add_argument("--render", default=None, metavar="JSON", help="write the section of a run saved by --json again")
    args = p.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        taken = saved.pop("provenance")
        command = f"{saved.pop('command', 'python -m disk.bench.drive')} (re-rendered by --render)"
        text = render(saved, {**taken, "command": command})
        write_section(Path(args.out), text, SECTION, command=command, taken=taken)
        print(text)
        return 0
    sizes = {**(QUICK if args.quick else FULL)}
    for key in sizes:
        if getattr(args, key) is not None:
            sizes[key] = getattr(args, key)
    if any(v < 1 for v in sizes.values()):
        p.error(f"rounds, steps, sessions and session steps must be >= 1, got {sizes}")
    taken = stamp()
    res = run(args.model, args.k, max_drive_connections=args.max_drive_connections, triton=args.triton, **sizes)
    command = " ".join(["python -m disk.bench.drive", *(sys.argv[1:] if argv is None else argv)])
    text = render(res, {**taken, "command": command})
    write_section(Path(args.out), text, SECTION, command=command, taken=taken)
    if args.json:
        Path(args.json).write_text(json.dumps({**res, "command": command, "provenance": taken}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
