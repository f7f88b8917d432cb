"""Stream a DISK rollout straight from Triton's ``disk_rollout`` model over gRPC (tritonclient):
:func:`stream_rollout` (sync) and :func:`astream_rollout` (asyncio). Both send the same request
(:func:`parameters`, :func:`rollout_inputs`) and read the same responses (:func:`step_of`)."""

from __future__ import annotations

import json
import queue
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Iterator, Optional

import numpy as np

ROLLOUT_MODEL = "disk_rollout"
INVALID_PREFIX = "invalid request: "  # how the server marks a rollout refused for its input


class RolloutError(RuntimeError):
    """The rollout failed: ``status`` is ``INVALID_ARG`` for a request the server refused (the
    message names the field and the limit), a gRPC status name (``UNAVAILABLE``, ...) when the
    stream broke, else empty (the rollout failed on the server)."""

    def __init__(self, message: str, status: str = ""):
        super().__init__(message)
        self.status = status

    @property
    def invalid(self) -> bool:
        return self.status == "INVALID_ARG"


@dataclass
class RolloutStep:
    """One streamed rollout step: the frames and poses of every sample, and the step's record."""

    step: int
    frames: np.ndarray  # uint8 [B, H, W, 3]
    trajectory: np.ndarray  # float32 [B, 15, 3]
    info: dict  # summaries, seeding, decisions, evaluations, timings
    trace: Optional[dict] = None  # {"config", "step"} when the request asked for traces
    extra: dict = field(default_factory=dict)


def parameters(settings: dict) -> dict:
    """Request settings as Triton request parameters: lists and dicts as JSON, floats with full
    precision (``repr``; the server validates them), ``None`` left out."""
    out = {}
    for k, v in settings.items():
        if v is None:
            continue
        if isinstance(v, (list, dict)):
            out[k] = json.dumps(v)
        elif isinstance(v, float):
            out[k] = repr(v)
        else:
            out[k] = v
    return out


def rollout_inputs(module: Any, frames: Optional[np.ndarray], poses: Optional[np.ndarray]) -> list:
    """The optional context tensors (``module``: ``tritonclient.grpc`` or ``tritonclient.grpc.aio``)."""
    if frames is None:
        return []
    f = module.InferInput("FRAMES", list(frames.shape), "UINT8")
    f.set_data_from_numpy(np.ascontiguousarray(frames, dtype=np.uint8))
    p = module.InferInput("POSES", list(poses.shape), "FP32")
    p.set_data_from_numpy(np.ascontiguousarray(poses, dtype=np.float32))
    return [f, p]


def error_of(error: Any) -> RolloutError:
    """An in-band stream error as a :class:`RolloutError` (a streamed error carries no status code:
    the server marks refused input with :data:`INVALID_PREFIX`)."""
    msg = str(error.message() if hasattr(error, "message") else error)
    status = getattr(error, "status", lambda: "")() or ("INVALID_ARG" if msg.startswith(INVALID_PREFIX) else "")
    return RolloutError(msg, status)


def step_of(result: Any) -> tuple[Optional[RolloutStep], bool]:
    """One response: its step (``None`` for the empty final response) and whether it is the last."""
    step = None
    raw = result.as_numpy("STEP")
    if raw is not None:
        info = json.loads(raw[0])
        trace_raw = result.as_numpy("TRACE")[0]
        step = RolloutStep(step=info["step"], frames=result.as_numpy("FRAMES"), trajectory=result.as_numpy("TRAJECTORY"),
                           info=info, trace=json.loads(trace_raw) if trace_raw else None)
    final = result.get_response().parameters.get("triton_final_response")
    return step, bool(final is not None and final.bool_param)


def stream_rollout(
    url: str,
    settings: dict,
    frames: Optional[np.ndarray] = None,
    poses: Optional[np.ndarray] = None,
    timeout: float = 300.0,
    cancel_after: Optional[int] = None,
    request_id: str = "",
) -> Iterator[RolloutStep]:
    """Start a rollout and yield its steps as they arrive. ``settings``: the request parameters
    (steps, seed, batch, scenario_seed, session_id, seed_states, trace, and the DISK settings).
    ``cancel_after``: cancel the stream after that many steps (for tests and interactive use).
    ``request_id``: the Triton request id (in Triton's log and traces, the orchestrator's log)."""
    import tritonclient.grpc as grpcclient

    client = grpcclient.InferenceServerClient(url)
    results: "queue.Queue" = queue.Queue()
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        client.async_stream_infer(
            ROLLOUT_MODEL, rollout_inputs(grpcclient, frames, poses), parameters=parameters(settings),
            enable_empty_final_response=True, request_id=request_id,
        )
        n = 0
        while True:
            result, error = results.get(timeout=timeout)
            if error is not None:
                raise error_of(error)
            step, final = step_of(result)
            if step is not None:
                yield step
                n += 1
                if cancel_after is not None and n >= cancel_after:
                    client.stop_stream(cancel_requests=True)
                    return
            if final:
                return
    finally:
        try:
            client.stop_stream()
        finally:
            client.close()


async def astream_rollout(
    client: Any,
    settings: dict,
    frames: Optional[np.ndarray] = None,
    poses: Optional[np.ndarray] = None,
    request_id: str = "",
) -> AsyncIterator[RolloutStep]:
    """:func:`stream_rollout` for asyncio. ``client``: a Triton gRPC address, or a
    ``tritonclient.grpc.aio.InferenceServerClient`` to reuse (it is left open). ``request_id``: the
    Triton request id (in Triton's log and traces, and in the orchestrator's log lines). Closing the
    generator early (``aclose``, ``break``) cancels the rollout on the server. A broken stream
    raises :class:`RolloutError` with the gRPC status name, as does a stream that ends without the
    rollout's final response."""
    import grpc
    import tritonclient.grpc.aio as grpcaio

    own = isinstance(client, str)
    if own:
        client = grpcaio.InferenceServerClient(client)
    inputs = rollout_inputs(grpcaio, frames, poses)

    async def requests():
        yield {"model_name": ROLLOUT_MODEL, "inputs": inputs, "parameters": parameters(settings),
               "enable_empty_final_response": True, "request_id": request_id}

    responses = client.stream_infer(inputs_iterator=requests())
    try:
        async for result, error in responses:
            if error is not None:
                raise error_of(error)
            step, final = step_of(result)
            if step is not None:
                yield step
            if final:
                return
        # the server closed the stream without its final response: the rollout did not finish
        raise RolloutError("the stream ended before the rollout's final response", "UNKNOWN")
    except grpc.aio.AioRpcError as e:
        raise RolloutError(f"{e.code().name}: {e.details()}", e.code().name) from e
    finally:
        responses.cancel()
        if own:
            await client.close()


def assemble_trace(steps: list[RolloutStep]) -> dict:
    """The trace (``disk-algorithm.md`` schema) from streamed steps that carried trace entries."""
    if not steps or steps[0].trace is None:
        raise ValueError("the rollout was not asked for traces (trace=true)")
    return {"config": steps[0].trace["config"], "steps": [s.trace["step"] for s in steps]}
