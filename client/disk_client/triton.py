"""Stream a DISK rollout straight from Triton's ``disk_rollout`` model over gRPC (tritonclient):
:func:`stream_rollout` (sync) and :func:`astream_rollout` (asyncio). Both send the same request
(:func:`parameters`, :func:`rollout_inputs`) and read the same responses (:func:`step_of`) into
:class:`~disk_client.step.Step`; the wire names are those of :mod:`disk_client.protocol`."""

from __future__ import annotations

import json
import queue
from collections.abc import AsyncGenerator, Iterator
from typing import Any, cast

import numpy as np

from . import protocol as P
from .step import Step, assemble_trace

__all__ = ["RolloutError", "Step", "assemble_trace", "astream_rollout", "parameters", "stream_rollout"]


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


def rollout_inputs(module: Any, frames: np.ndarray | None, poses: np.ndarray | None) -> list:
    """The optional context tensors (``module``: ``tritonclient.grpc`` or ``tritonclient.grpc.aio``)."""
    if frames is None:
        return []
    f = module.InferInput(P.IN_FRAMES, list(frames.shape), "UINT8")
    f.set_data_from_numpy(np.ascontiguousarray(frames, dtype=np.uint8))
    poses = cast(np.ndarray, poses)  # given together with frames
    p = module.InferInput(P.IN_POSES, list(poses.shape), "FP32")
    p.set_data_from_numpy(np.ascontiguousarray(poses, dtype=np.float32))
    return [f, p]


def error_of(error: Any) -> RolloutError:
    """An in-band stream error as a :class:`RolloutError` (a streamed error carries no status code:
    the server marks refused input with :data:`~disk_client.protocol.INVALID_PREFIX`)."""
    msg = str(error.message() if hasattr(error, "message") else error)
    status = getattr(error, "status", lambda: "")() or ("INVALID_ARG" if msg.startswith(P.INVALID_PREFIX) else "")
    return RolloutError(msg, status)


def step_of(result: Any) -> tuple[Step | None, bool]:
    """One response: its step (``None`` for the empty final response) and whether it is the last."""
    step = None
    raw = result.as_numpy(P.OUT_STEP)
    if raw is not None:
        event = P.StepEvent.model_validate_json(raw[0])
        trace_raw = result.as_numpy(P.OUT_TRACE)[0]
        if trace_raw:
            event.trace = P.StepTrace.model_validate_json(trace_raw)
        step = Step(result.as_numpy(P.OUT_FRAMES), result.as_numpy(P.OUT_TRAJECTORY), event)
    final = result.get_response().parameters.get("triton_final_response")
    return step, bool(final is not None and final.bool_param)


def stream_rollout(
    url: str,
    settings: dict,
    frames: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    timeout: float = 300.0,
    cancel_after: int | None = None,
    request_id: str = "",
) -> Iterator[Step]:
    """Start a rollout and yield its steps as they arrive. ``settings``: the request parameters
    (steps, seed, batch, scenario_seed, session_id, seed_states, trace, and the DISK settings).
    ``cancel_after``: cancel the stream after that many steps (for tests and interactive use).
    ``request_id``: the Triton request id (in Triton's log and traces, the orchestrator's log)."""
    import tritonclient.grpc as grpcclient

    client = grpcclient.InferenceServerClient(url)
    results: queue.Queue = queue.Queue()
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        client.async_stream_infer(
            P.ROLLOUT_MODEL,
            rollout_inputs(grpcclient, frames, poses),
            parameters=parameters(settings),
            enable_empty_final_response=True,
            request_id=request_id,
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
    frames: np.ndarray | None = None,
    poses: np.ndarray | None = None,
    request_id: str = "",
) -> AsyncGenerator[Step, None]:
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
        yield {
            "model_name": P.ROLLOUT_MODEL,
            "inputs": inputs,
            "parameters": parameters(settings),
            "enable_empty_final_response": True,
            "request_id": request_id,
        }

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
