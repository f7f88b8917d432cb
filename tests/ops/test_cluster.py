"""The cluster on loopback: 2 Triton servers (analytic model), 2 gateways (``disk serve`` processes
over both servers, sessions in one real Redis), under locust; one Triton server is killed mid-load
and started again.

What must hold: no stream is garbled or ends without a ``summary`` or an ``error`` event; only streams
in flight at the kill end with an error (kind ``backend``, counting the frames that came); every
rollout started after the kill completes; every session continues across gateways and across the
kill with the seeding of its last streamed step; the restarted server takes rollouts again.

A third gateway knows only the server that is killed: one long rollout streams through it at the
kill, so a stream certainly in flight there ends with the error event whatever the load's timing.

The gateways use a static ``--triton-url`` list (discovery by DNS is tested in test_gateway); no
rollout may answer 500 while a server is up."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from prom import metric, metrics

from disk_client.gateway import GatewayClient
from redis_server import RedisServer, free_port
from sse import Stream

pytestmark = [pytest.mark.triton, pytest.mark.redis, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
STEPS, K, USERS = 8, 30, 4


class GatewayProcess:
    def __init__(self, triton_urls, session_url, log_file):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.args = [sys.executable, "-m", "disk.cli", "serve", "--port", str(self.port), "--model", "analytic",
                     "--session-url", session_url, "--max-concurrency", "16"]
        for u in triton_urls:
            self.args += ["--triton-url", u]
        self.env = dict(os.environ, PYTHONPATH=f"{ROOT / 'server'}:{ROOT / 'client'}", DISK_API_KEYS="")
        self.log_file = log_file

    def __enter__(self):
        self.process = subprocess.Popen(self.args, env=self.env, stdout=open(self.log_file, "ab"), stderr=subprocess.STDOUT)
        with GatewayClient(self.url, timeout=2) as client:
            ready = client.wait_ready(120, alive=lambda: self.process.poll() is None)
        assert self.process.poll() is None, f"the gateway exited (log: {self.log_file})"
        assert ready, "the gateway did not become ready"
        return self

    def __exit__(self, *exc):
        self.process.terminate()
        try:
            self.process.wait(15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)


def steps_served(server) -> float:
    try:
        return metric(metrics(server), "disk_rollout_steps_total")
    except OSError:
        return 0.0


def wait_for(condition, timeout, what):
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, what
        time.sleep(0.5)


def test_loopback_cluster_survives_a_triton_server_dying_under_load(tmp_path):
    pytest.importorskip("pytriton")
    if importlib.util.find_spec("locust") is None:  # not imported here: it monkey-patches the process
        pytest.skip("locust is not installed")
    from disk.triton.launcher import TritonServer

    log = tmp_path / "rollouts.jsonl"
    servers = [TritonServer.on_free_ports(env={"DISK_MODEL": "analytic"}, log_file=tmp_path / f"triton{i}.log")
               for i in range(2)]
    with RedisServer() as redis:
        try:
            for s in servers:
                s.start(timeout=240)
            urls = [s.grpc_url for s in servers]
            with GatewayProcess(urls, redis.url, tmp_path / "gw0.log") as g0, \
                    GatewayProcess(urls, redis.url, tmp_path / "gw1.log") as g1, \
                    GatewayProcess(urls[:1], redis.url, tmp_path / "gw-pinned.log") as pinned:
                env = dict(os.environ, DISK_CLUSTER_GATEWAYS=f"{g0.url},{g1.url}", DISK_CLUSTER_LOG=str(log),
                           DISK_CLUSTER_STEPS=str(STEPS), DISK_CLUSTER_K=str(K))
                locust = subprocess.Popen(
                    [sys.executable, "-m", "locust", "-f", str(ROOT / "tests" / "cluster_locustfile.py"), "--headless",
                     "-u", str(USERS), "-r", str(USERS), "-t", "400s", "--host", g0.url, "--only-summary",
                     "--stop-timeout", "60", "--csv", str(tmp_path / "locust")],
                    env=env, stdout=open(tmp_path / "locust.log", "ab"), stderr=subprocess.STDOUT)
                try:
                    # load on both servers, then the first one dies mid-load
                    wait_for(lambda: all(steps_served(s) >= 3 * STEPS for s in servers), 180, "both servers under load")
                    # at a moment when rollouts are streaming from it
                    wait_for(lambda: streaming(servers[0]), 90, "rollouts streaming from server 0")
                    # and one of them certainly: a long rollout from the gateway that knows only server 0,
                    # killed under it once it streams (the load's short rollouts may all be between frames)
                    probe = Stream(pinned.url, {"steps": 200, "seed": 7, "disk": {"diffusion_steps": K}})
                    probe.start()
                    assert probe.started.wait(60) and probe.is_alive(), "the pinned rollout did not stream"
                    killed_at = time.time()
                    servers[0].kill()
                    # the other one carries the load alone for a while
                    before = steps_served(servers[1])
                    wait_for(lambda: steps_served(servers[1]) >= before + 3 * STEPS, 120, "the survivor serves on")
                    restarted_at = time.time()
                    servers[0].start(timeout=240)  # same ports: the gateways find it by themselves
                    wait_for(lambda: steps_served(servers[0]) >= 2 * STEPS, 120, "the restarted server takes rollouts")
                    time.sleep(3)
                    (tmp_path / "events.json").write_text(json.dumps({"killed_at": killed_at, "restarted_at": restarted_at}))
                finally:
                    locust.send_signal(signal.SIGTERM)
                    try:
                        locust.wait(90)
                    except subprocess.TimeoutExpired:
                        locust.kill()
                        locust.wait(10)
                import redis as redis_client

                sessions_in_redis = redis_client.Redis(port=redis.port).zcard("disk:{sessions}:index")
        finally:
            for s in servers:
                s.stop()

    # the pinned rollout ends with an error event, counting the frames that came
    events = probe.events()
    (kind, error), frames = events[-1], len(events) - 1
    assert kind == "error" and error["kind"] == "backend" and error["steps_streamed"] == frames, events[-1]
    assert 1 <= frames < 200, frames
    records = [json.loads(line) for line in log.read_text().splitlines()]
    check(records, killed_at, restarted_at)
    assert sessions_in_redis == USERS


def streaming(server, wait_s=1.0) -> bool:
    """Rollouts in flight on ``server`` now and a second ago, and steps streamed in between."""
    a, steps = metric(metrics(server), "disk_active_rollouts"), steps_served(server)
    time.sleep(wait_s)
    return a >= 2 and metric(metrics(server), "disk_active_rollouts") >= 2 and steps_served(server) >= steps + 2


# today's TritonBackend closes a server's shared channel when one request finds the server down, and
# a concurrent request's health call on that channel raises asyncio.CancelledError (not caught as an
# Exception): the gateway answers 500. The fix belongs to the backend's failover (another change).


def check(records, killed_at, restarted_at):
    assert len(records) >= 10, records
    assert not [r for r in records if r["status"] == 500], "a rollout answered 500 while a server was up"
    for r in records:
        assert not r["garbled"], r
        assert r["end"] in ("summary", "error"), r  # never silently cut
        if r["end"] == "summary":
            assert r["steps"] == list(range(STEPS)) and r["summary_steps"] == STEPS, r
        else:
            # the server died under the stream: an error event, counting the frames that came
            assert r["error_kind"] == "backend" and r["steps_streamed"] == len(r["steps"]), r
            assert r["steps"] == list(range(len(r["steps"]))), r
            assert r["t_start"] < killed_at < r["t_end"], r  # only streams in flight at the kill
    after = [r for r in records if r["t_start"] > killed_at]
    assert after and all(r["end"] == "summary" for r in after), [r for r in after if r["end"] != "summary"]
    assert any(r["t_start"] > restarted_at for r in records)
    # every session continues with the seeding of its last streamed step, across gateways and the kill
    crossed = 0
    for session in {r["session"] for r in records}:
        mine = sorted((r for r in records if r["session"] == session and r["steps"]), key=lambda r: r["t_start"])
        for prev, cur in zip(mine, mine[1:]):
            want = [0.01 * (1 + b) for b in prev["last_beta"]]
            assert cur["first_theta"] == want, (session, prev, cur)
            crossed += prev["gateway"] != cur["gateway"]
    assert crossed >= USERS
