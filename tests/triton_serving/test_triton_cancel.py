"""A cancelled rollout: the orchestrator's final response is a CANCELLED error (against a real
tritonserver, analytic model), and the gateway's Triton backend takes such a response for a
cancellation, not for a failure of the server.

Triton 2.51's gRPC frontend drops every response of a stream its client cancelled ("skipping
response generation as grpc transaction was cancelled"), and a streamed error carries only its
message, no status code. So the client here sees its own CANCELLED status, and what the orchestrator
sent as its final response is read from its log line, which names the code of the error it sent."""

import asyncio
import json
import queue
import threading
import time

import pytest

pytest.importorskip("pytriton", reason="the Triton server comes from the nvidia-pytriton wheel (.[triton])")
pytest.importorskip("tritonclient.grpc")

from disk.orchestration import Cancelled  # noqa: E402
from disk.triton import protocol as P  # noqa: E402
from disk.triton.launcher import TritonServer  # noqa: E402
from disk_client import protocol as wire  # noqa: E402
from disk_client.triton import parameters, stream_rollout  # noqa: E402
from prom import metric, metrics  # noqa: E402

STEPS = 200  # far more than run before the cancellation lands (the analytic model: ~0.1 s a step)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    log = tmp_path_factory.mktemp("triton") / "triton.log"
    triton = TritonServer.on_free_ports(log_file=log, env={"DISK_MODEL": "analytic"}).start(timeout=300)
    yield triton
    triton.stop()


def orchestrator_lines(server, request_id):
    out = []
    for line in server.log_file.read_text(errors="replace").splitlines():
        if line.startswith("{"):
            try:
                doc = json.loads(line)
            except ValueError:
                continue
            if doc.get("request_id") == request_id:
                out.append(doc)
    return out


@pytest.mark.triton
@pytest.mark.slow
def test_a_cancelled_rollout_ends_with_a_cancelled_error_and_the_server_keeps_serving(server):
    import tritonclient.grpc as grpcclient

    before = metrics(server)
    results: queue.Queue = queue.Queue()
    client = grpcclient.InferenceServerClient(server.grpc_url)
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        client.async_stream_infer(
            wire.ROLLOUT_MODEL,
            [],
            parameters=parameters({"steps": STEPS, "batch": 4, "seed": 0}),
            enable_empty_final_response=True,
            request_id="cancel-1",
        )
        for _ in range(2):  # two rollout steps, then the client cancels
            result, error = results.get(timeout=120)
            assert error is None, error
            assert result.as_numpy(wire.OUT_STEP) is not None
        client.stop_stream(cancel_requests=True)
        after: list = []
        while not results.empty():
            after.append(results.get())
    finally:
        client.close()
    # the client's view: its own stream's CANCELLED status; no response arrives after it
    errors = [e for _, e in after if e is not None]
    assert [e.status() for e in errors] == ["StatusCode.CANCELLED"], errors

    # the orchestrator's view: it stopped long before its last step and sent a CANCELLED final error
    deadline = time.time() + 30
    while not [x for x in orchestrator_lines(server, "cancel-1") if x["event"] == "rollout cancelled"]:
        assert time.time() < deadline, f"no 'rollout cancelled' line: {orchestrator_lines(server, 'cancel-1')}"
        time.sleep(0.2)
    (done,) = [x for x in orchestrator_lines(server, "cancel-1") if x["event"] == "rollout cancelled"]
    assert done["final_error"] == "CANCELLED", done
    steps = done["steps_done"]
    assert 2 <= steps < STEPS, done
    assert done["error"] == f"{P.CANCELLED_PREFIX}the request was cancelled after {steps} of {STEPS} rollout steps"
    assert not [x for x in orchestrator_lines(server, "cancel-1") if x["level"] == "error"]
    now = metrics(server)

    def moved(outcome):
        name = "disk_rollout_requests_total"
        return metric(now, name, outcome=outcome) - metric(before, name, outcome=outcome)

    assert (moved("cancelled"), moved("error"), moved("ok")) == (1, 0, 0)
    assert metric(now, "disk_active_rollouts") == 0

    # and the next request is served in full
    got = list(stream_rollout(server.grpc_url, {"steps": 2, "seed": 1}, request_id="after-cancel"))
    assert [s.step for s in got] == [0, 1]


# -- the gateway's Triton backend -------------------------------------------------------------------


class Events:
    def __init__(self):
        self.failovers: list = []
        self.states: list = []

    def failover(self, server, reason):
        self.failovers.append(server)

    def server_state(self, server, up):
        self.states.append((server, up))

    def cancelled(self):
        pass

    def server_left(self, server):
        pass


def fake_stream(message, calls):
    """``astream_rollout`` whose server answers with the final error ``message`` at once."""
    from disk_client.triton import RolloutError

    async def astream_rollout(client, settings, frames=None, poses=None, request_id=""):
        calls.append(settings)
        raise RolloutError(message)
        yield  # an async generator, as the real one

    return astream_rollout


def run_backend(monkeypatch, message):
    """One rollout through a TritonBackend over two (fake) servers: the exception it raised, how
    many servers it was sent to, the backend's events, the first server and its channel then."""
    import disk_client.triton
    from disk.gateway.triton_backend import TritonBackend
    from disk_client.protocol import RolloutRequest

    calls: list = []
    monkeypatch.setattr(disk_client.triton, "astream_rollout", fake_stream(message, calls))

    async def go():
        backend = TritonBackend(["127.0.0.1:9", "127.0.0.1:10"])
        backend._monitor = lambda: asyncio.sleep(3600)  # no health probes: the servers stay as they are
        backend.events = events = Events()
        try:
            with pytest.raises(Exception) as raised:
                async for _ in backend.stream(RolloutRequest(steps=3), None, None, threading.Event()):
                    pass
            first = backend.servers["127.0.0.1:9"]
            return raised.value, len(calls), events, (first, first.channel)
        finally:
            await backend.close()

    return asyncio.run(go())


def test_the_gateway_takes_a_cancelled_final_error_for_a_cancellation(monkeypatch):
    from disk.gateway.backends import BackendFailure

    message = f"{P.CANCELLED_PREFIX}the request was cancelled after 1 of 3 rollout steps"
    e, sent, events, (first, channel) = run_backend(monkeypatch, message)
    assert isinstance(e, Cancelled) and not isinstance(e, BackendFailure), repr(e)
    assert "after 1 of 3 rollout steps" in str(e) and "127.0.0.1:9" in str(e)
    # a cancellation, not a failure: not retried on the other server, the server not marked down,
    # its channel kept for the next stream
    assert sent == 1 and events.failovers == [] and ("127.0.0.1:9", False) not in events.states
    assert channel is not None and not channel.retired and first.active == 0 and first.up is None


def test_a_failed_rollout_still_fails_over(monkeypatch):
    from disk.gateway.backends import BackendUnavailable

    e, sent, events, _ = run_backend(monkeypatch, "rollout failed: boom")
    assert isinstance(e, BackendUnavailable) and "boom" in str(e), repr(e)
    assert sent == 2 and events.failovers == ["127.0.0.1:9", "127.0.0.1:10"]
