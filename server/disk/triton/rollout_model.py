"""The ``disk_rollout`` Triton model: the decoupled BLS orchestrator (``async def execute``).

It runs the embedded engine (:class:`disk.orchestration.RolloutEngine`) with
:class:`~disk.triton.networks.TritonNetworks`, streams one response per rollout step and closes the
stream with the final flag (a cancelled rollout: with a CANCELLED error saying after how many steps
it stopped). Concurrent rollouts run side by side in the instance's event loop; their branch
samplings meet in the branch models, which batch them (:mod:`disk.triton.network_models`).
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend
from pydantic import ValidationError

from disk_client import protocol as wire
from disk_client.errors import MAX_ERROR_CHARS, describe_validation_error
from disk_client.protocol import RolloutRequest

from ..logs import bind_request_id, get_logger
from ..logs import configure as configure_logs
from ..orchestration import Cancelled
from ..service import RolloutService
from ..service_rules import InvalidRequest
from ..sessions import open_session_store
from ..settings import get_settings
from ..tracing import TRACE_PARAMETER, rollout_span
from . import protocol as P
from .common import MAX_THREADS, InvalidArgument, code, code_name, error, input_tensor, load
from .networks import ROLLOUT_REQUEST, TritonNetworks, throttled, wait_on_bls_threads

log = get_logger("disk.triton.rollout")
CANCEL_POLL_S = 0.02  # how often a rollout asks Triton whether its stream was cancelled


def _json_tensor(name: str, doc) -> pb_utils.Tensor:
    data = b"" if doc is None else json.dumps(doc, allow_nan=False).encode()  # JSON only: no NaN / Infinity
    return pb_utils.Tensor(name, np.array([data], dtype=np.object_))


class RolloutModel:
    """The ``disk_rollout`` BLS orchestrator (decoupled, ``async def execute``)."""

    def initialize(self, args: dict) -> None:
        configure_logs()  # JSON lines on the stub's stderr: Triton's log (disk triton forwards it)
        self.model, params = load(args, "rollout")
        settings = get_settings()
        sessions = open_session_store(  # DISK_SESSION_URL: Redis, shared with the gateways
            settings.session_url,
            ttl_s=float(params.get("session_ttl_s") or settings.session_ttl_s),
            max_sessions=int(params.get("max_sessions") or settings.max_sessions),
        )
        # torch threads the network models and the frame decoder compute with while this rollout is
        # the orchestrator's only one (0: each one's own count): one of them computes at a time then,
        # so it may take the cores that concurrent rollouts' models would otherwise share
        alone = int(params.get("threads_alone") or 0)
        if not 0 <= alone <= MAX_THREADS:
            raise ValueError(f"threads_alone: must be in [0, {MAX_THREADS}], got {alone}")
        self.rollouts = 0  # in flight in this instance

        def threads() -> int:
            return alone if self.rollouts == 1 else 0

        self.networks = TritonNetworks(self.model, settings.triton_sampling, threads)
        self.service = RolloutService(self.model, self.networks, sessions=sessions)
        from .metrics import RolloutMetrics

        self.metrics = RolloutMetrics()

    # -- parsing and validation -------------------------------------------------------------------
    def _parse(self, request):
        raw = request.parameters()
        try:
            params = json.loads(raw) if raw else {}
        except (json.JSONDecodeError, RecursionError) as e:
            raise InvalidArgument(f"parameters: not valid JSON ({str(e)[:80]})") from e
        if not isinstance(params, dict):
            raise InvalidArgument("parameters: expected key/value request parameters")
        params.pop(TRACE_PARAMETER, None)  # the caller's trace context (disk.tracing), no setting
        try:
            req = RolloutRequest.from_flat(params, context=self.service.settings.request_limits())
        except ValidationError as e:
            raise InvalidArgument(describe_validation_error(e)) from e
        except ValueError as e:
            raise InvalidArgument(str(e)) from e
        return req, input_tensor(request, wire.IN_FRAMES), input_tensor(request, wire.IN_POSES)

    # -- one response per rollout step --------------------------------------------------------------
    def _response(self, req: RolloutRequest, result) -> pb_utils.InferenceResponse:
        from ..orchestration.trace import step_info, step_trace

        doc = step_info(result, req.session_id)
        trace = step_trace(req.disk, result, req.trace_sample) if req.trace else None
        return pb_utils.InferenceResponse(
            output_tensors=[
                pb_utils.Tensor(wire.OUT_FRAMES, result.frames.numpy()),
                pb_utils.Tensor(wire.OUT_TRAJECTORY, result.trajectory.numpy().astype(np.float32)),
                _json_tensor(wire.OUT_STEP, doc),
                _json_tensor(wire.OUT_TRACE, trace),
            ]
        )

    async def _run(self, request) -> None:
        # this rollout's task: its log lines and its BLS requests carry the request id; with
        # Triton's OpenTelemetry traces on, a span of its own and one per BLS request (disk.tracing)
        request_id = request.request_id()
        bind_request_id(request_id)
        ROLLOUT_REQUEST.set(request_id)
        with rollout_span(request, request_id):
            await self._rollout(request)

    async def _rollout(self, request) -> None:
        t_start = time.perf_counter()
        sender = request.get_response_sender()
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL
        self.rollouts += 1  # from here, so that a rollout alone encodes its context with threads_alone
        try:
            try:
                req, frames, poses = self._parse(request)
                # a scenario's context is rendered (numpy, 0.1-0.2 s a sample) off the event loop: the
                # other rollouts' requests go on meanwhile
                frames, poses = await self.service.acontext(req, frames, poses)
                with self.networks.computing():
                    state = self.service.start(req, frames, poses)
            except (InvalidArgument, InvalidRequest, ValueError) as e:
                self.metrics.request("invalid")
                log.info("rollout invalid", error=str(e)[:300])
                sender.send(error(wire.INVALID_PREFIX + str(e)[:MAX_ERROR_CHARS]), flags=final)
                return
            except Exception as e:  # noqa: BLE001 - the stream must still be closed
                self.metrics.request("error")
                log.exception("rollout could not start")
                sender.send(error(f"rollout could not start: {e}", pb_utils.TritonError.INTERNAL), flags=final)
                return
            await self._steps(req, state, sender, t_start)
        finally:
            self.rollouts -= 1

    async def _steps(self, req: RolloutRequest, state, sender, t_start: float) -> None:
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL
        self.metrics.active(+1)
        log.info("rollout started", steps=req.steps, session_id=req.session_id)
        outcome, done = "ok", 0
        fields: dict[str, Any] = {}  # for the last log line
        try:
            t0 = time.perf_counter()
            cancelled = throttled(sender.is_cancelled, CANCEL_POLL_S)
            async for result in self.service.astream(req, state, cancelled=cancelled):
                self.metrics.step(result, time.perf_counter() - t0, req.disk.policy)
                done += 1
                # the last step's response closes the stream itself (clients that do not ask for an
                # empty final response, such as tritonclient's asyncio client, still see the end)
                sender.send(self._response(req, result), flags=final if done == req.steps else 0)
                t0 = time.perf_counter()
        except Cancelled:
            # the final response says so (a CANCELLED error, not an empty response that reads as
            # a rollout that finished); Triton drops it when the client's gRPC stream is gone, but
            # a caller whose request Triton cancelled otherwise sees why and when it stopped
            outcome = "cancelled"
            message = f"{P.CANCELLED_PREFIX}the request was cancelled after {done} of {req.steps} rollout steps"
            failure = pb_utils.TritonError(message, code("CANCELLED"))
            sender.send(pb_utils.InferenceResponse(error=failure), flags=final)
            fields.update(final_error=code_name(failure.code()), error=message)
        except Exception as e:  # noqa: BLE001 - reported to the client, the server keeps serving
            outcome = "error"
            if P.BRANCH_BUSY in str(e):
                # a branch model holds branch_max_queue requests: this server is full, not broken
                # (the gateway tries another server before the first frame, else answers 503)
                log.warning("rollout refused by a full branch model", error=str(e)[:300])
                sender.send(error(f"rollout failed: {e}", code("UNAVAILABLE")), flags=final)
            else:
                log.exception("rollout failed")
                sender.send(error(f"rollout failed: {e}", pb_utils.TritonError.INTERNAL), flags=final)
        finally:
            self.metrics.active(-1)
            self.metrics.request(outcome)
            log.info(
                f"rollout {outcome}", steps_done=done, duration_s=round(time.perf_counter() - t_start, 4), **fields
            )

    async def execute(self, requests):
        wait_on_bls_threads()
        await asyncio.gather(*(self._run(r) for r in requests))
