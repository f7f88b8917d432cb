"""The Triton python-backend models, as classes the thin ``model.py`` files subclass.

- :class:`NetworkModel` (``mst``, ``trajdit``, ``visdit``): one network evaluation per request,
  requests of a dynamic batch concatenated along the batch dimension and evaluated together; or,
  for the branch models, a whole branch's sampling per request (see the class).
- :class:`RolloutModel` (``disk_rollout``): the decoupled BLS orchestrator. It runs the embedded
  engine (:class:`disk.orchestration.RolloutEngine`) with :class:`TritonNetworks`, streams one
  response per rollout step and closes the stream with the final flag (a cancelled rollout: with a
  CANCELLED error saying after how many steps it stopped).

Weights and model choice come from the model's ``parameters`` (``model``, ``checkpoint``,
``threads``), falling back to the ``DISK_*`` settings.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any, cast

import numpy as np
import torch
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend
from pydantic import ValidationError

from ..logs import bind_request_id, get_logger
from ..logs import configure as configure_logs
from ..models import load_world_model
from ..models.base import cond_spec, pack_cond, unpack_cond
from ..orchestration import Cancelled
from ..orchestration.rollout import BranchSampling, LocalNetworks, run_sync
from ..schemas import MAX_ERROR_CHARS, DiskConfig, RolloutRequest, describe_validation_error
from ..service import InvalidRequest, RolloutService
from ..sessions import open_session_store
from ..settings import get_settings
from ..tracing import TRACE_PARAMETER, rollout_span
from . import protocol as P
from .condcache import CondCache, key_list
from .networks import ROLLOUT_REQUEST, TritonNetworks, from_pb, throttled, to_pb

log = get_logger("disk.triton.rollout")
CANCEL_POLL_S = 0.02  # how often a rollout asks Triton whether its stream was cancelled
MAX_THREADS = 256  # bound on a request's THREADS and on threads_alone (the ``threads`` setting's bound)


class InvalidArgument(ValueError):
    pass


def _parameters(args: dict) -> dict:
    config = json.loads(args["model_config"])
    return {k: v.get("string_value", "") for k, v in config.get("parameters", {}).items()}


def _device(args: dict, params: dict) -> str:
    if args.get("model_instance_kind") == "GPU":
        return f"cuda:{args.get('model_instance_device_id', 0)}"
    # a CPU instance may still keep its tensors on a GPU (the orchestrator's frame codec)
    return params.get("device") or "cpu"


def _load(args: dict, role: str):
    params = _parameters(args)
    settings = get_settings()
    if params.get("threads"):
        torch.set_num_threads(int(params["threads"]))
    name = params.get("model") or settings.model
    checkpoint = params.get("checkpoint") or settings.checkpoint
    loaded = load_world_model(
        name, checkpoint or None, _device(args, params), settings.weight_seed, parts=P.PARTS[role]
    )
    return loaded.model, params


def _cancelled_code():
    """The code of a cancelled rollout's final error: CANCELLED (Triton 2.51's Python backend has
    it; one without it gets UNKNOWN, and the message still says it was cancelled). Looked up when
    needed: ``pb_utils`` has no ``TritonError`` yet while the model module is being imported."""
    return getattr(pb_utils.TritonError, "CANCELLED", pb_utils.TritonError.UNKNOWN)


def _code_name(code) -> str:
    """The name of a ``TritonError`` code, for the log line (what was sent, read back from it)."""
    names = [n for n in dir(pb_utils.TritonError) if n.isupper() and getattr(pb_utils.TritonError, n) == code]
    return names[0] if names else str(code)


def _error(message: str, code=None) -> pb_utils.InferenceResponse:
    code = pb_utils.TritonError.INVALID_ARG if code is None else code
    return pb_utils.InferenceResponse(error=pb_utils.TritonError(message, code))


def _input(request, name: str):
    t = pb_utils.get_input_tensor_by_name(request, name)
    return None if t is None else from_pb(t)


_WIRE = {torch.float32: "FP32", torch.float64: "FP64", torch.int64: "INT64", torch.bool: "BOOL"}


class CondMiss(Exception):
    pass


class NetworkModel:
    """One of the three networks; ``branch`` is ``mst``, ``trajectory`` or ``vision``.

    A branch model answers two kinds of request. An evaluation (``X``, ``T``, the conditioning):
    the velocity ``V``. The branch models keep the packed conditioning they were sent
    (:class:`CondCache`, parameter ``cond_cache_mb``): such a request names its rows by ``CKEY``
    and carries ``COND`` only when the orchestrator has not sent them to this model before. A
    sampling (``SAMPLER`` present: the initial noise ``X``, ``COND``, the grid and the seeded
    parameters, see :mod:`disk_client.protocol`): the branch's whole sampling, run by
    :meth:`disk.orchestration.Networks.sample` over this process's network, answering the clean
    ``SAMPLE``, the controller's ``RECORD`` and ``CONTROLLER_S``."""

    branch = "mst"

    def initialize(self, args: dict) -> None:
        self.model, params = _load(args, self.branch)
        self.threads = torch.get_num_threads()  # the configured count (parameter ``threads``)
        self.spec = cond_spec(self.model)
        self.device = self.model.device
        t, (n, c) = self.model.context_frames, self.model.vision_shape
        d = sum(int(np.prod(s)) for s in self.spec.values())
        self.shapes = {
            "mst": {P.LATENTS: (t, n, c), P.POSES: (t, 3)},
            "trajectory": {P.X: tuple(self.model.trajectory_shape), P.TIME: (1,)},
            "vision": {P.X: (n, c), P.TIME: (1,), P.POSE: (3,)},
        }[self.branch]
        self.cond_width = d
        mb = float(params.get("cond_cache_mb") or 256)
        self.cache = CondCache(int(mb * 2**20)) if self.branch != "mst" else None
        self.cache_metric: dict[str, Any] | None = None
        if self.cache is not None:
            self.cache_family = family = pb_utils.MetricFamily(  # kept: its metrics need it alive
                "disk_cond_cache_total",
                "COND cache lookups and stores of a branch model",
                pb_utils.MetricFamily.COUNTER,
            )
            model = json.loads(args["model_config"])["name"]
            self.cache_metric = {
                o: family.Metric(labels={"model": model, "outcome": o}) for o in ("hit", "miss", "store")
            }

    def _tensor(self, request, name: str, shape: tuple, dtype=torch.float32, required: bool = True):
        x = _input(request, name)
        if x is None:
            if required:
                raise InvalidArgument(f"{name}: missing input")
            return None
        if tuple(x.shape[1:]) != shape:
            raise InvalidArgument(f"{name}: expected shape [batch, {', '.join(map(str, shape))}], got {list(x.shape)}")
        if x.dtype != dtype:
            raise InvalidArgument(f"{name}: expected {_WIRE[dtype]}, got {x.dtype}")
        if dtype.is_floating_point and not bool(torch.isfinite(x).all()):
            raise InvalidArgument(f"{name}: must be finite (found NaN or Inf)")
        return x

    def _threads(self, request) -> int:
        """The request's THREADS (0: none asked)."""
        t = self._tensor(request, P.THREADS, (1,), torch.int64, required=False)
        if t is None:
            return 0
        if not bool(((t >= 0) & (t <= MAX_THREADS)).all()):
            raise InvalidArgument(f"{P.THREADS}: must be in [0, {MAX_THREADS}] (0: the model's own), got {t.tolist()}")
        return int(t.max()) if t.numel() else 0

    def _read(self, request) -> dict:
        out = {name: self._tensor(request, name, shape) for name, shape in self.shapes.items()}
        if self.cache is None:
            return out
        batch = out[P.X].shape[0]
        cond = self._tensor(request, P.COND, (self.cond_width,), required=False)
        keys = self._tensor(request, P.COND_KEY, (2,), torch.int64, required=False)
        for name, x in ((P.COND, cond), (P.COND_KEY, keys)):
            if x is not None and x.shape[0] != batch:
                raise InvalidArgument(f"{name}: expected {batch} rows (the batch of X), got {x.shape[0]}")
        if keys is None:
            if cond is None:
                raise InvalidArgument(f"{P.COND}: missing input (send COND, or CKEY naming rows sent before)")
        else:
            names = key_list(keys)
            metric = cast("dict[str, Any]", self.cache_metric)  # made with the cache
            if cond is not None:
                self.cache.put(names, cond)
                metric["store"].increment(len(names))
            else:
                cond = self.cache.get(names)
                if cond is None:
                    metric["miss"].increment(1)
                    raise CondMiss(f"{P.COND_MISS}: {self.branch} holds no COND row for some of the {len(names)} keys")
                metric["hit"].increment(1)
        out[P.COND] = cond
        return out

    def _read_sample(self, request) -> tuple[BranchSampling, dict]:
        names = {name: shape for name, shape in self.shapes.items() if name != P.TIME}
        out = {name: self._tensor(request, name, shape) for name, shape in names.items()}
        out[P.COND] = self._tensor(request, P.COND, (self.cond_width,))
        batch = out[P.X].shape[0]
        raw = pb_utils.get_input_tensor_by_name(request, P.SAMPLER).as_numpy().reshape(-1)
        if raw.shape[0] != batch or any(r != raw[0] for r in raw):
            raise InvalidArgument(f"{P.SAMPLER}: expected the same settings for each of the {batch} rows")
        try:
            text = raw[0].decode() if isinstance(raw[0], bytes) else str(raw[0])
            config = DiskConfig.model_validate_json(text)
        except (ValidationError, UnicodeDecodeError) as e:
            detail = describe_validation_error(e) if isinstance(e, ValidationError) else "not UTF-8"
            raise InvalidArgument(f"{P.SAMPLER}: {detail}"[:MAX_ERROR_CHARS]) from e
        k = config.diffusion_steps
        grid = self._tensor(request, P.GRID, (k + 1,), torch.float64)
        warmup = self._tensor(request, P.WARMUP, (1,), torch.int64)
        theta = self._tensor(request, P.THETA, (1,), torch.float64)
        force = self._tensor(request, P.FORCE, (k,), torch.bool, required=False)
        checked = ((P.GRID, grid), (P.WARMUP, warmup), (P.THETA, theta), (P.FORCE, force))
        for name, x in (*checked, *out.items()):
            if x is not None and x.shape[0] != batch:
                raise InvalidArgument(f"{name}: expected {batch} rows (the batch of X), got {x.shape[0]}")
        if bool((grid != grid[:1]).any()):
            raise InvalidArgument(f"{P.GRID}: expected the same time grid for each of the {batch} rows")
        if bool((warmup < 0).any()):
            raise InvalidArgument(f"{P.WARMUP}: must be >= 0, got {int(warmup.min())}")
        if bool((theta < 0).any()):
            raise InvalidArgument(f"{P.THETA}: must be >= 0, got {float(theta.min()):g}")
        out[P.THREADS] = self._threads(request)
        plan = BranchSampling(
            self.branch,
            config,
            warmup[:, 0].clone(),
            theta[:, 0].clone(),
            grid[0].clone(),
            None if force is None else force.T.contiguous(),
        )
        return plan, out

    def _use_threads(self, n: int) -> None:
        if n and n != torch.get_num_threads():
            torch.set_num_threads(n)

    def _sample(self, plan: BranchSampling, x: dict) -> list:
        self._use_threads(x[P.THREADS] or self.threads)
        dev = self.device
        cond = unpack_cond(x[P.COND].to(dev), self.spec)
        pose = x[P.POSE].to(dev) if self.branch == "vision" else None
        done = run_sync(LocalNetworks(self.model).sample(plan, x[P.X].to(dev), cond, pose))
        b = done.x.shape[0]
        return [
            to_pb(P.SAMPLE, done.x.float()),
            to_pb(P.RECORD, done.record.pack()),
            to_pb(P.CONTROLLER_S, torch.full((b, 1), done.controller_s, dtype=torch.float64)),
        ]

    def _evaluate(self, x: dict) -> torch.Tensor:
        dev = self.device
        if self.branch == "mst":
            return pack_cond(self.model.condition(x[P.LATENTS].to(dev), x[P.POSES].to(dev)))
        cond = unpack_cond(x[P.COND].to(dev), self.spec)
        t = x[P.TIME][:, 0].to(dev)
        if self.branch == "trajectory":
            return self.model.trajectory_velocity(x[P.X].to(dev), t, cond)
        return self.model.vision_velocity(x[P.X].to(dev), t, cond, x[P.POSE].to(dev))

    def execute(self, requests):
        responses = [None] * len(requests)
        good, inputs, threads = [], [], 0
        for i, r in enumerate(requests):
            try:
                if self.branch != "mst" and pb_utils.get_input_tensor_by_name(r, P.SAMPLER) is not None:
                    # a whole branch's sampling: run on its own (its K evaluations are its batch)
                    plan, x = self._read_sample(r)
                    try:
                        responses[i] = pb_utils.InferenceResponse(output_tensors=self._sample(plan, x))
                    except Exception as e:  # noqa: BLE001 - this request fails, the batch goes on
                        responses[i] = _error(f"{self.branch} sampling failed: {e}", pb_utils.TritonError.INTERNAL)
                    continue
                asked = self._threads(r)
                inputs.append(self._read(r))
                good.append(i)
                threads = max(threads, asked)
            except InvalidArgument as e:
                responses[i] = _error(str(e))
            except CondMiss as e:  # not the client's fault: the orchestrator resends with COND
                responses[i] = _error(
                    str(e), getattr(pb_utils.TritonError, "UNAVAILABLE", pb_utils.TritonError.INTERNAL)
                )
        if good:
            self._use_threads(threads or self.threads)
            # one evaluation for the whole dynamic batch
            names = list(inputs[0])
            sizes = [x[names[0]].shape[0] for x in inputs]
            merged = {k: torch.cat([x[k] for x in inputs]) for k in names} if len(inputs) > 1 else inputs[0]
            with torch.inference_mode():
                out = self._evaluate(merged).float().contiguous()
            name = P.COND if self.branch == "mst" else P.VELOCITY
            for i, part in zip(good, torch.split(out, sizes)):
                responses[i] = pb_utils.InferenceResponse(output_tensors=[to_pb(name, part.contiguous())])
        return responses


def _json_tensor(name: str, doc) -> pb_utils.Tensor:
    data = b"" if doc is None else json.dumps(doc, allow_nan=False).encode()  # JSON only: no NaN / Infinity
    return pb_utils.Tensor(name, np.array([data], dtype=np.object_))


class RolloutModel:
    """The ``disk_rollout`` BLS orchestrator (decoupled, ``async def execute``)."""

    def initialize(self, args: dict) -> None:
        configure_logs()  # JSON lines on the stub's stderr: Triton's log (disk triton forwards it)
        self.model, params = _load(args, "rollout")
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
        return req, _input(request, P.IN_FRAMES), _input(request, P.IN_POSES)

    # -- one response per rollout step --------------------------------------------------------------
    def _response(self, req: RolloutRequest, result) -> pb_utils.InferenceResponse:
        from ..orchestration.trace import step_info, step_trace

        doc = step_info(result, req.session_id)
        trace = step_trace(req.disk, result, req.trace_sample) if req.trace else None
        return pb_utils.InferenceResponse(
            output_tensors=[
                pb_utils.Tensor(P.OUT_FRAMES, result.frames.numpy()),
                pb_utils.Tensor(P.OUT_TRAJECTORY, result.trajectory.numpy().astype(np.float32)),
                _json_tensor(P.OUT_STEP, doc),
                _json_tensor(P.OUT_TRACE, trace),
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
                sender.send(_error(P.INVALID_PREFIX + str(e)[:MAX_ERROR_CHARS]), flags=final)
                return
            except Exception as e:  # noqa: BLE001 - the stream must still be closed
                self.metrics.request("error")
                log.exception("rollout could not start")
                sender.send(_error(f"rollout could not start: {e}", pb_utils.TritonError.INTERNAL), flags=final)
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
            error = pb_utils.TritonError(message, _cancelled_code())
            sender.send(pb_utils.InferenceResponse(error=error), flags=final)
            fields.update(final_error=_code_name(error.code()), error=message)
        except Exception as e:  # noqa: BLE001 - reported to the client, the server keeps serving
            outcome = "error"
            log.exception("rollout failed")
            sender.send(_error(f"rollout failed: {e}", pb_utils.TritonError.INTERNAL), flags=final)
        finally:
            self.metrics.active(-1)
            self.metrics.request(outcome)
            log.info(
                f"rollout {outcome}", steps_done=done, duration_s=round(time.perf_counter() - t_start, 4), **fields
            )

    async def execute(self, requests):
        await asyncio.gather(*(self._run(r) for r in requests))
