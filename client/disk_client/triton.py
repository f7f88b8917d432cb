"""Stream a DISK rollout straight from Triton's ``disk_rollout`` model over gRPC (tritonclient)."""

from __future__ import annotations

import json
import queue
from dataclasses import dataclass, field
from typing import Iterator, Optional

import numpy as np

ROLLOUT_MODEL = "disk_rollout"
INVALID_PREFIX = "invalid request: "  # how the server marks a rollout refused for its input


class RolloutError(RuntimeError):
    """The server answered the rollout with an error (``status`` is Triton's, e.g. INVALID_ARG)."""

    def __init__(self, message: str, status: str = ""):
        super().__init__(message)
        self.status = status


@dataclass
class RolloutStep:
    """One streamed rollout step: the frames and poses of every sample, and the step's record."""

    step: int
    frames: np.ndarray  # uint8 [B, H, W, 3]
    trajectory: np.ndarray  # float32 [B, 15, 3]
    info: dict  # summaries, seeding, decisions, evaluations, timings
    trace: Optional[dict] = None  # {"config", "step"} when the request asked for traces
    extra: dict = field(default_factory=dict)


def _parameters(settings: dict) -> dict:
    out = {}
    for k, v in settings.items():
        if v is None:
            continue
        if isinstance(v, (list, dict)):
            out[k] = json.dumps(v)
        elif isinstance(v, float):
            out[k] = repr(v)  # full precision, validated server-side
        else:
            out[k] = v
    return out


def stream_rollout(
    url: str,
    settings: dict,
    frames: Optional[np.ndarray] = None,
    poses: Optional[np.ndarray] = None,
    timeout: float = 300.0,
    cancel_after: Optional[int] = None,
) -> Iterator[RolloutStep]:
    """Start a rollout and yield its steps as they arrive. ``settings``: the request parameters
    (steps, seed, batch, scenario_seed, session_id, seed_states, trace, and the DISK settings).
    ``cancel_after``: cancel the stream after that many steps (for tests and interactive use)."""
    import tritonclient.grpc as grpcclient

    client = grpcclient.InferenceServerClient(url)
    inputs = []
    if frames is not None:
        f = grpcclient.InferInput("FRAMES", list(frames.shape), "UINT8")
        f.set_data_from_numpy(np.ascontiguousarray(frames, dtype=np.uint8))
        p = grpcclient.InferInput("POSES", list(poses.shape), "FP32")
        p.set_data_from_numpy(np.ascontiguousarray(poses, dtype=np.float32))
        inputs = [f, p]
    results: "queue.Queue" = queue.Queue()
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        client.async_stream_infer(
            ROLLOUT_MODEL, inputs, parameters=_parameters(settings), enable_empty_final_response=True
        )
        n = 0
        while True:
            result, error = results.get(timeout=timeout)
            if error is not None:
                msg = str(error.message() if hasattr(error, "message") else error)
                # a streamed error carries no status code: the server marks refused input
                status = getattr(error, "status", lambda: "")() or ("INVALID_ARG" if msg.startswith(INVALID_PREFIX) else "")
                raise RolloutError(msg, status)
            response = result.get_response()
            final = response.parameters.get("triton_final_response")
            if result.as_numpy("STEP") is not None:
                trace_raw = result.as_numpy("TRACE")[0]
                yield RolloutStep(
                    step=json.loads(result.as_numpy("STEP")[0])["step"],
                    frames=result.as_numpy("FRAMES"),
                    trajectory=result.as_numpy("TRAJECTORY"),
                    info=json.loads(result.as_numpy("STEP")[0]),
                    trace=json.loads(trace_raw) if trace_raw else None,
                )
                n += 1
                if cancel_after is not None and n >= cancel_after:
                    client.stop_stream(cancel_requests=True)
                    return
            if final is not None and final.bool_param:
                return
    finally:
        try:
            client.stop_stream()
        finally:
            client.close()


def assemble_trace(steps: list[RolloutStep]) -> dict:
    """The trace (``disk-algorithm.md`` schema) from streamed steps that carried trace entries."""
    if not steps or steps[0].trace is None:
        raise ValueError("the rollout was not asked for traces (trace=true)")
    return {"config": steps[0].trace["config"], "steps": [s.trace["step"] for s in steps]}
