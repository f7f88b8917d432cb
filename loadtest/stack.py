"""What the load test's scripts share (``loadtest/run.py`` and its ``--bench-batching``, batching.py): a
gateway on free loopback ports (:class:`Stack`), locust headless on a scenario, and the figures of its
records (streams or sessions)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# disk and disk_client from the checkout, for run.py and batching.py alike (both import this module)
sys.path[:0] = [str(ROOT / "server"), str(ROOT / "client")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """A gateway (embedded engine, or over a local Triton) on free loopback ports."""

    def __init__(self, backend: str, model: str, env: dict | None = None, log: Path | None = None):
        self.backend, self.model, self.extra_env = backend, model, dict(env or {})
        self.log = log  # the gateway's log lines (stderr) go here; None: discarded
        self.triton = None
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        env = dict(
            os.environ,
            DISK_MODEL=self.model,
            DISK_MAX_CONCURRENCY="64",
            PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}",
            **self.extra_env,
        )
        args = [sys.executable, "-m", "disk.cli", "serve", "--port", str(self.port), "--model", self.model]
        if self.backend == "triton":
            from disk.triton.launcher import TritonServer

            self.triton = TritonServer.on_free_ports(env={"DISK_MODEL": self.model}).start(timeout=180)
            args += ["--triton-url", self.triton.grpc_url]
        err = open(self.log, "w") if self.log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed in __exit__
        self.gateway = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=err)
        if self.log is not None:
            err.close()  # the gateway holds its own descriptor
        from disk_client.gateway import GatewayClient

        with GatewayClient(self.url, timeout=2) as client:
            if client.wait_ready(120, alive=lambda: self.gateway.poll() is None):
                return self
        self.__exit__()
        raise RuntimeError("the gateway did not become ready")

    def __exit__(self, *exc):
        self.gateway.terminate()
        try:
            self.gateway.wait(15)
        except subprocess.TimeoutExpired:
            self.gateway.kill()
        if self.triton is not None:
            self.triton.stop()


# the scenarios: their locustfile, and the file of their records (one JSON line per stream or session)
SCENARIOS = {"rollouts": ("locustfile.py", "streams.jsonl"), "drive": ("drive_locustfile.py", "sessions.jsonl")}


def locust_records(
    url: str, users: int, seconds: int, policy: str, steps: int, out: Path, scenario: str = "rollouts"
) -> list[dict]:
    """locust headless on ``scenario`` for ``seconds``; its CSV and HTML reports in ``out``, and its
    records (one per stream or session, their exact durations: see the locustfiles)."""
    out.mkdir(parents=True, exist_ok=True)
    prefix = out / "stats"
    locustfile, records = SCENARIOS[scenario]
    record = out / records
    record.unlink(missing_ok=True)
    env = dict(os.environ, DISK_LT_POLICY=policy, DISK_LT_STEPS=str(steps), DISK_LT_RECORD=str(record))
    cmd = [
        sys.executable,
        "-m",
        "locust",
        "-f",
        str(ROOT / "loadtest" / locustfile),
        "--headless",
        "-u",
        str(users),
        "-r",
        str(users),
        "-t",
        f"{seconds}s",
        "--host",
        url,
        "--csv",
        str(prefix),
        "--html",
        str(out / "report.html"),
        "--only-summary",
        "--stop-timeout",
        "120",
    ]
    subprocess.run(
        cmd, env=env, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds + 300
    )
    return [json.loads(line) for line in record.read_text().splitlines()] if record.exists() else []


def run_locust(url: str, users: int, seconds: int, policy: str, steps: int, out: Path) -> dict:
    streams = locust_records(url, users, seconds, policy, steps, out)
    return {"users": users, "policy": policy, **stream_stats(streams, steps, seconds), "records": streams}


def session_stats(sessions: list[dict], seconds: float) -> dict:
    """The drive scenario's figures from its sessions' records: sessions, failed ones and their errors
    by status, completed steps per second over the run, percentiles of the step time (numpy's linear
    interpolation) and of the open (the handshake and the opened answer)."""
    steps = [t for s in sessions for t in s["steps_s"]]
    opens = [s["open_s"] for s in sessions if s["open_s"] is not None]
    failed = [s for s in sessions if s["error"]]
    by_status: dict[str, int] = {}
    for s in failed:
        by_status[str(s["status"])] = by_status.get(str(s["status"]), 0) + 1

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    n = len(sessions)
    return {
        "sessions": n,
        "failures": len(failed),
        "failure_ratio": len(failed) / n if n else 1.0,
        "errors": dict(sorted(by_status.items())),
        "steps": len(steps),
        "steps_per_s": len(steps) / seconds,
        "step_p50_s": pct(steps, 50),
        "step_p95_s": pct(steps, 95),
        "open_p50_s": pct(opens, 50),
    }


def stream_stats(streams: list[dict], steps: int, seconds: float) -> dict:
    """A cell's figures from its streams' exact durations (the locustfile's record): counts, completed
    rollout steps per second over the cell, and percentiles (numpy's linear interpolation; locust's
    CSV rounds a stream above 10 s to whole seconds). ``stream_s``: every successful stream's time,
    for intervals."""
    ok = [s for s in streams if not s["error"]]
    whole = [s["total_s"] for s in ok]
    first = [s["first_s"] for s in ok if s["first_s"] is not None]

    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    n = len(streams)
    return {
        "streams": n,
        "failures": n - len(ok),
        "failure_ratio": (n - len(ok)) / n if n else 1.0,
        "rollouts_per_s": n / seconds,
        "steps_per_s": len(ok) * steps / seconds,
        "p50_s": pct(whole, 50),
        "p95_s": pct(whole, 95),
        "ttff_p50_s": pct(first, 50),
        "ttff_p95_s": pct(first, 95),
        "stream_s": whole,
    }


def brief(r: dict) -> dict:
    """A cell's result without its per-stream lists (for the console)."""
    return {k: v for k, v in r.items() if k not in ("stream_s", "records")}
