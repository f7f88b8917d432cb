"""The Triton python-backend models, as classes the thin ``model.py`` files subclass.

- :class:`NetworkModel` (``mst``, ``trajdit``, ``visdit``): one network evaluation per request,
  requests of a dynamic batch concatenated along the batch dimension and evaluated together.
- :class:`RolloutModel` (``disk_rollout``): the decoupled BLS orchestrator. It runs the embedded
  engine (:class:`disk.orchestration.RolloutEngine`) with :class:`TritonNetworks`, streams one
  response per rollout step and closes the stream with the final flag.

Weights and model choice come from the model's ``parameters`` (``model``, ``checkpoint``,
``threads``), falling back to the ``DISK_*`` settings.
"""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import torch
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend
from pydantic import ValidationError

from ..models import load_world_model
from ..models.base import cond_spec, pack_cond, unpack_cond
from ..orchestration import Cancelled, RolloutEngine
from ..schemas import BRANCHES, RolloutRequest, describe_validation_error
from ..settings import get_settings
from . import protocol as P
from .networks import TritonNetworks, from_pb, to_pb
from .sessions import SessionStore


class InvalidArgument(ValueError):
    pass


def _parameters(args: dict) -> dict:
    config = json.loads(args["model_config"])
    return {k: v.get("string_value", "") for k, v in config.get("parameters", {}).items()}


def _device(args: dict) -> str:
    if args.get("model_instance_kind") == "GPU":
        return f"cuda:{args.get('model_instance_device_id', 0)}"
    return "cpu"


def _load(args: dict):
    params = _parameters(args)
    settings = get_settings()
    if params.get("threads"):
        torch.set_num_threads(int(params["threads"]))
    name = params.get("model") or settings.model
    checkpoint = params.get("checkpoint") or settings.checkpoint
    return load_world_model(name, checkpoint or None, _device(args), settings.weight_seed).model, params


def _error(message: str, code=None) -> "pb_utils.InferenceResponse":
    code = pb_utils.TritonError.INVALID_ARG if code is None else code
    return pb_utils.InferenceResponse(error=pb_utils.TritonError(message, code))


def _input(request, name: str):
    t = pb_utils.get_input_tensor_by_name(request, name)
    return None if t is None else from_pb(t)


class NetworkModel:
    """One of the three networks; ``branch`` is ``mst``, ``trajectory`` or ``vision``."""

    branch = "mst"

    def initialize(self, args: dict) -> None:
        self.model, _ = _load(args)
        self.spec = cond_spec(self.model)
        self.device = self.model.device
        t, (n, c) = self.model.context_frames, self.model.vision_shape
        d = sum(int(np.prod(s)) for s in self.spec.values())
        self.shapes = {
            "mst": {P.LATENTS: (t, n, c), P.POSES: (t, 3)},
            "trajectory": {P.X: tuple(self.model.trajectory_shape), P.TIME: (1,), P.COND: (d,)},
            "vision": {P.X: (n, c), P.TIME: (1,), P.COND: (d,), P.POSE: (3,)},
        }[self.branch]

    def _read(self, request) -> dict:
        out = {}
        for name, shape in self.shapes.items():
            x = _input(request, name)
            if x is None:
                raise InvalidArgument(f"{name}: missing input")
            if tuple(x.shape[1:]) != shape:
                raise InvalidArgument(f"{name}: expected shape [batch, {', '.join(map(str, shape))}], got {list(x.shape)}")
            if x.dtype != torch.float32:
                raise InvalidArgument(f"{name}: expected FP32, got {x.dtype}")
            if not bool(torch.isfinite(x).all()):
                raise InvalidArgument(f"{name}: must be finite (found NaN or Inf)")
            out[name] = x
        return out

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
        good, inputs = [], []
        for i, r in enumerate(requests):
            try:
                inputs.append(self._read(r))
                good.append(i)
            except InvalidArgument as e:
                responses[i] = _error(str(e))
        if good:
            # one evaluation for the whole dynamic batch
            sizes = [x[next(iter(self.shapes))].shape[0] for x in inputs]
            merged = {k: torch.cat([x[k] for x in inputs]) for k in self.shapes} if len(inputs) > 1 else inputs[0]
            out = self._evaluate(merged).float().contiguous()
            name = P.COND if self.branch == "mst" else P.VELOCITY
            for i, part in zip(good, torch.split(out, sizes)):
                responses[i] = pb_utils.InferenceResponse(output_tensors=[to_pb(name, part.contiguous())])
        return responses


def _json_tensor(name: str, doc) -> "pb_utils.Tensor":
    data = b"" if doc is None else json.dumps(doc).encode()
    return pb_utils.Tensor(name, np.array([data], dtype=np.object_))


class RolloutModel:
    """The ``disk_rollout`` BLS orchestrator (decoupled, ``async def execute``)."""

    def initialize(self, args: dict) -> None:
        self.model, params = _load(args)
        self.engine = RolloutEngine(self.model, TritonNetworks(self.model))
        self.settings = get_settings()
        self.sessions = SessionStore(
            ttl_s=float(params.get("session_ttl_s") or 600), max_sessions=int(params.get("max_sessions") or 1024)
        )
        from .metrics import RolloutMetrics

        self.metrics = RolloutMetrics()

    # -- parsing and validation -------------------------------------------------------------------
    def _parse(self, request):
        raw = request.parameters()
        try:
            params = json.loads(raw) if raw else {}
        except json.JSONDecodeError as e:
            raise InvalidArgument(f"parameters: not valid JSON ({e})") from e
        try:
            req = RolloutRequest.from_flat(params)
        except ValidationError as e:
            raise InvalidArgument(describe_validation_error(e)) from e
        except ValueError as e:
            raise InvalidArgument(str(e)) from e
        s = self.settings
        if req.steps > s.max_rollout_steps:
            raise InvalidArgument(f"steps: must be <= {s.max_rollout_steps}, got {req.steps}")
        frames, poses = _input(request, P.IN_FRAMES), _input(request, P.IN_POSES)
        if (frames is None) != (poses is None):
            raise InvalidArgument("FRAMES and POSES: pass both (the client's own context) or neither (a scenario)")
        if frames is None:
            if req.batch > s.max_batch:
                raise InvalidArgument(f"batch: must be <= {s.max_batch}, got {req.batch}")
            frames, poses = self._scenario(req)
        elif frames.dim() >= 1 and frames.shape[0] > s.max_batch:
            raise InvalidArgument(f"FRAMES: batch must be <= {s.max_batch}, got {frames.shape[0]}")
        batch = frames.shape[0] if frames.dim() else 0
        if not 0 <= req.trace_sample < max(batch, 1):
            raise InvalidArgument(f"trace_sample: must be in [0, {batch - 1}], got {req.trace_sample}")
        if req.seed_states is not None and len(req.seed_states) != batch:
            raise InvalidArgument(f"seed_states: expected {batch} entries (one per sample), got {len(req.seed_states)}")
        return req, frames, poses

    def _scenario(self, req: RolloutRequest):
        from ..world import Scene

        base = req.seed if req.scenario_seed is None else req.scenario_seed
        size = self.model.codec.image_size
        t = self.model.context_frames
        try:
            scenes = [
                Scene.from_scenario(req.scenario, base + b, image_size=size) if req.scenario else Scene(base + b, image_size=size)
                for b in range(req.batch)
            ]
        except ValueError as e:
            raise InvalidArgument(f"scenario: {e}") from e
        ctx = [sc.context(index=t - 1, frames=t) for sc in scenes]
        return torch.stack([torch.from_numpy(f) for f, _ in ctx]), torch.stack([torch.from_numpy(p) for _, p in ctx])

    # -- one response per rollout step --------------------------------------------------------------
    def _response(self, req: RolloutRequest, result) -> "pb_utils.InferenceResponse":
        from ..orchestration.trace import step_entry

        doc = {
            "step": result.step,
            "batch": result.batch,
            "session_id": req.session_id,
            "warmup": result.warmup.tolist(),
            "theta": result.theta.tolist(),
            "beta": result.beta.tolist(),
            "seed_states": [s.model_dump() for s in result.seed_states()],
            "evaluations": {b: result.evaluations(b).tolist() for b in BRANCHES},
            "decisions": {
                b: ["".join("C" if m else "S" for m in col) for col in result.records[b].decisions.T.tolist()]
                for b in BRANCHES
            },
            "gate_triggers": result.gate_triggers().tolist(),
            "network_calls": result.network_calls,
            "timings": result.timings,
        }
        trace = None
        if req.trace:
            trace = {"config": req.disk.trace_config(), "step": step_entry(result, req.trace_sample)}
        return pb_utils.InferenceResponse(
            output_tensors=[
                pb_utils.Tensor(P.OUT_FRAMES, result.frames.numpy()),
                pb_utils.Tensor(P.OUT_TRAJECTORY, result.trajectory.numpy().astype(np.float32)),
                _json_tensor(P.OUT_STEP, doc),
                _json_tensor(P.OUT_TRACE, trace),
            ]
        )

    async def _run(self, request) -> None:
        sender = request.get_response_sender()
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL
        try:
            req, frames, poses = self._parse(request)
            seeds = [req.seed + b for b in range(frames.shape[0])]
            seed_states = req.seed_states
            if seed_states is None and req.session_id is not None:
                stored = self.sessions.get(req.session_id)
                if stored is not None and len(stored) == len(seeds):
                    seed_states = stored
            state = self.engine.start(frames, poses, seeds, seed_states=seed_states, start_step=req.start_step)
        except (InvalidArgument, ValueError) as e:
            self.metrics.request("invalid")
            sender.send(_error(str(e)), flags=final)
            return
        self.metrics.active(+1)
        outcome = "ok"
        try:
            for _ in range(req.steps):
                if sender.is_cancelled():
                    raise Cancelled("cancelled between rollout steps")
                t0 = time.perf_counter()
                result = await self.engine.astep(state, req.disk, cancelled=sender.is_cancelled)
                self.metrics.step(result, time.perf_counter() - t0)
                if req.session_id is not None:
                    self.sessions.put(req.session_id, result.seed_states())
                sender.send(self._response(req, result))
            sender.send(flags=final)
        except Cancelled:
            outcome = "cancelled"
            sender.send(flags=final)
        except Exception as e:  # noqa: BLE001 - reported to the client, the server keeps serving
            outcome = "error"
            sender.send(_error(f"rollout failed: {e}", pb_utils.TritonError.INTERNAL), flags=final)
        finally:
            self.metrics.active(-1)
            self.metrics.request(outcome)

    async def execute(self, requests):
        await asyncio.gather(*(self._run(r) for r in requests))
        return None
