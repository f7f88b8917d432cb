"""The network models of the Triton repository: ``mst``, ``trajdit`` and ``visdit``.

- :class:`MstModel` (``mst``): one MST forward per request; the requests of a dynamic batch are
  concatenated along the batch dimension and evaluated together.
- :class:`BranchModel` (``trajdit``, ``visdit``; decoupled): continuous batching inside the model,
  as Triton's vLLM backend does it. ``execute`` reads and checks each request and hands it to the
  engine's own :class:`~disk.orchestration.batching.Batcher`, which runs on one thread of this model
  process, and returns at once; each request is answered on its own response sender as soon as its
  work is done. A request is either a branch's whole sampling (``SAMPLER`` present: the initial
  noise, the conditioning, the grid and the seeded parameters; answered with the clean ``SAMPLE``,
  the controller's ``RECORD`` and ``CONTROLLER_S``) or one evaluation (``X``, ``T``, the
  conditioning by ``COND`` or ``CKEY``; answered ``V``). Both run the engine's own code through
  :class:`~disk.orchestration.batching.BatchingNetworks`: a sampling is
  :meth:`disk.orchestration.Networks.sample` (the controller and the sampler, as in the embedded
  engine), and the batcher merges, at every diffusion step, the network calls of all samplings and
  evaluations in the model at that moment (a sample the step policy skips is in no call). A request
  joins at the next diffusion-step boundary and leaves when its own K steps are done.

  Cancel: a sampling stops between two diffusion steps when its client cancels it (gRPC) or when a
  request with ``CANCEL`` names its ``TICKET`` (the orchestrator's: a BLS request cannot be
  cancelled in Triton 2.51); it is answered CANCELLED and the others go on. Backpressure: an
  instance holds at most ``branch_max_queue`` requests; past that it answers UNAVAILABLE.
  ``branch_max_batch`` bounds the samples of one network call.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend
from pydantic import ValidationError

from disk_client.errors import MAX_ERROR_CHARS, describe_validation_error
from disk_client.protocol import DiskConfig

from ..logs import get_logger
from ..models.base import cond_spec, pack_cond, unpack_cond
from ..orchestration import Cancelled
from ..orchestration.batching import Batcher, BatchingNetworks, once
from ..orchestration.rollout import BranchSampling, LocalNetworks
from ..settings import get_settings
from . import protocol as P
from .common import MAX_THREADS, WIRE, InvalidArgument, code, error, input_tensor, load, model_name
from .condcache import CondCache, key_list
from .cores import CoreShare
from .networks import throttled, to_pb

log = get_logger("disk.triton.network")
# how often a sampling asks Triton whether its client cancelled it (a round trip to the Triton process;
# the orchestrator's CANCEL, a flag, is seen at every diffusion step)
CANCEL_POLL_S = 0.25


class CondMiss(Exception):
    pass


class NetworkModel:
    """What the three network models share: the weights of their part of the world model, the
    shapes they check requests against, and reading a request's tensors; ``branch`` is ``mst``,
    ``trajectory`` or ``vision``."""

    branch = "mst"

    def initialize(self, args: dict) -> None:
        self.model, self.params = load(args, self.branch)
        self.name = model_name(args)
        self.threads = torch.get_num_threads()  # the configured count (parameter ``threads``)
        self.spec = cond_spec(self.model)
        self.device = self.model.device
        t, (n, c) = self.model.context_frames, self.model.vision_shape
        self.shapes = {
            "mst": {P.LATENTS: (t, n, c), P.POSES: (t, 3)},
            "trajectory": {P.X: tuple(self.model.trajectory_shape), P.TIME: (1,)},
            "vision": {P.X: (n, c), P.TIME: (1,), P.POSE: (3,)},
        }[self.branch]
        self.cond_width = sum(int(np.prod(s)) for s in self.spec.values())
        # CPU configurations: compute with threads_alone threads while no other network model holds
        # work (disk.triton.cores), with the asked or the model's own ``threads`` otherwise
        self.threads_alone = int(self.params.get("threads_alone") or 0)
        self.cores = CoreShare(self.branch)

    def finalize(self) -> None:
        self.cores.close()

    def _threads_for(self, asked: int) -> int:
        """The torch threads of a call whose requests asked for ``asked`` (0: none)."""
        n = asked or self.threads
        if self.threads_alone and not self.cores.others_busy():
            n = max(n, self.threads_alone)
        return n

    def _tensor(self, request, name: str, shape: tuple, dtype=torch.float32, required: bool = True):
        x = input_tensor(request, name)
        if x is None:
            if required:
                raise InvalidArgument(f"{name}: missing input")
            return None
        if tuple(x.shape[1:]) != shape:
            raise InvalidArgument(f"{name}: expected shape [batch, {', '.join(map(str, shape))}], got {list(x.shape)}")
        if x.dtype != dtype:
            raise InvalidArgument(f"{name}: expected {WIRE[dtype]}, got {x.dtype}")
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

    def _use_threads(self, n: int) -> None:
        if n and n != torch.get_num_threads():
            torch.set_num_threads(n)


class MstModel(NetworkModel):
    """The MST: one forward per request, a dynamic batch's requests evaluated together."""

    def execute(self, requests):
        self.cores.set_busy(True)
        try:
            return self._execute(requests)
        finally:
            self.cores.set_busy(False)

    def _execute(self, requests):
        responses: list[Any] = [None] * len(requests)
        good, inputs, threads = [], [], 0
        for i, r in enumerate(requests):
            try:
                asked = self._threads(r)
                inputs.append({name: self._tensor(r, name, shape) for name, shape in self.shapes.items()})
                good.append(i)
                threads = max(threads, asked)
            except InvalidArgument as e:
                responses[i] = error(str(e))
        if good:
            self._use_threads(self._threads_for(threads))
            sizes = [x[P.LATENTS].shape[0] for x in inputs]
            merged = {k: torch.cat([x[k] for x in inputs]) for k in inputs[0]} if len(inputs) > 1 else inputs[0]
            dev = self.device
            with torch.inference_mode():
                out = pack_cond(self.model.condition(merged[P.LATENTS].to(dev), merged[P.POSES].to(dev)))
            for i, part in zip(good, torch.split(out.float().contiguous(), sizes)):
                responses[i] = pb_utils.InferenceResponse(output_tensors=[to_pb(P.COND, part.contiguous())])
        return responses


@dataclass
class Job:
    """A request in a branch model's batch: its sender, what it asked, when it came."""

    sender: Any
    threads: int  # the torch threads asked (0: the model's own)
    ticket: int | None = None  # a sampling's TICKET (the name its CANCEL gives)
    received: float = field(default_factory=time.perf_counter)
    cancel: bool = False  # a CANCEL request named it
    kind: str = "evaluation"  # or "sampling"

    def cancelled_check(self) -> Callable[[], bool]:
        asked = throttled(self.sender.is_cancelled, CANCEL_POLL_S)
        return lambda: self.cancel or asked()


class BranchModel(NetworkModel):
    """TrajDiT or VisDiT, decoupled, batching concurrent requests per diffusion step (see the module)."""

    branch = "trajectory"

    def initialize(self, args: dict) -> None:
        super().initialize(args)
        from .metrics import BranchMetrics

        settings = get_settings()
        self.max_queue = settings.branch_max_queue
        mb = float(self.params.get("cond_cache_mb") or 256)
        self.cache = CondCache(int(mb * 2**20))
        self.metrics = BranchMetrics(self.name)
        self.lock = threading.Lock()
        self.jobs: dict[int, Job] = {}  # in the batch, by id
        self.tickets: dict[int, Job] = {}  # samplings in the batch, by TICKET
        self.networks = BatchingNetworks(LocalNetworks(self.model))
        self.batcher = Batcher(
            f"disk-{self.name}", max_batch=settings.branch_max_batch, threads=self._wanted, observe=self.metrics.call
        )

    def finalize(self) -> None:
        self.batcher.shutdown(wait=False, cancel_futures=True)
        super().finalize()

    def _wanted(self) -> int:
        """The torch threads of the next merged call: for the most any request in the batch asked."""
        with self.lock:
            asked = max((j.threads for j in self.jobs.values()), default=0)
        return self._threads_for(asked)

    # -- reading requests ---------------------------------------------------------------------------
    def _cond(self, request, batch: int) -> torch.Tensor:
        cond = self._tensor(request, P.COND, (self.cond_width,), required=False)
        keys = self._tensor(request, P.COND_KEY, (2,), torch.int64, required=False)
        for name, x in ((P.COND, cond), (P.COND_KEY, keys)):
            if x is not None and x.shape[0] != batch:
                raise InvalidArgument(f"{name}: expected {batch} rows (the batch of X), got {x.shape[0]}")
        if keys is None:
            if cond is None:
                raise InvalidArgument(f"{P.COND}: missing input (send COND, or CKEY naming rows sent before)")
            return cond
        names = key_list(keys)
        if cond is not None:
            self.cache.put(names, cond)
            self.metrics.cache("store", len(names))
            return cond
        cond = self.cache.get(names)
        if cond is None:
            self.metrics.cache("miss", 1)
            raise CondMiss(f"{P.COND_MISS}: {self.branch} holds no COND row for some of the {len(names)} keys")
        self.metrics.cache("hit", 1)
        return cond

    def _read_evaluation(self, request) -> dict:
        out = {name: self._tensor(request, name, shape) for name, shape in self.shapes.items()}
        out[P.COND] = self._cond(request, out[P.X].shape[0])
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
        ticket = self._tensor(request, P.TICKET, (1,), torch.int64, required=False)
        checked = ((P.GRID, grid), (P.WARMUP, warmup), (P.THETA, theta), (P.FORCE, force), (P.TICKET, ticket))
        for name, x in (*checked, *out.items()):
            if x is not None and x.shape[0] != batch:
                raise InvalidArgument(f"{name}: expected {batch} rows (the batch of X), got {x.shape[0]}")
        if bool((grid != grid[:1]).any()):
            raise InvalidArgument(f"{P.GRID}: expected the same time grid for each of the {batch} rows")
        if bool((warmup < 0).any()):
            raise InvalidArgument(f"{P.WARMUP}: must be >= 0, got {int(warmup.min())}")
        if bool((theta < 0).any()):
            raise InvalidArgument(f"{P.THETA}: must be >= 0, got {float(theta.min()):g}")
        if ticket is not None and bool((ticket != ticket[:1]).any()):
            raise InvalidArgument(f"{P.TICKET}: expected the same ticket for each of the {batch} rows")
        out[P.TICKET] = None if ticket is None else int(ticket[0, 0])
        plan = BranchSampling(
            self.branch,
            config,
            warmup[:, 0].clone(),
            theta[:, 0].clone(),
            grid[0].clone(),
            None if force is None else force.T.contiguous(),
        )
        return plan, out

    # -- the work, on the batcher's thread -------------------------------------------------------------
    async def _sample(self, job: Job, plan: BranchSampling, x: dict) -> list:
        self.metrics.queued(time.perf_counter() - job.received)
        dev = self.device
        cond = unpack_cond(x[P.COND].to(dev), self.spec)
        pose = x[P.POSE].to(dev) if self.branch == "vision" else None
        # (no inference_mode around an await: the batcher's thread runs other requests' steps meanwhile;
        # the models' calls enter it themselves)
        done = await self.networks.sample(plan, x[P.X].to(dev), cond, pose, cancelled=job.cancelled_check())
        b = done.x.shape[0]
        return [
            to_pb(P.SAMPLE, done.x.float()),
            to_pb(P.RECORD, done.record.pack()),
            to_pb(P.CONTROLLER_S, torch.full((b, 1), done.controller_s, dtype=torch.float64)),
        ]

    async def _evaluate(self, job: Job, x: dict) -> list:
        self.metrics.queued(time.perf_counter() - job.received)
        dev = self.device
        cond = unpack_cond(x[P.COND].to(dev), self.spec)
        t = x[P.TIME][:, 0].to(dev)
        if self.branch == "trajectory":
            v = await self.networks.trajectory(x[P.X].to(dev), t, cond)
        else:
            v = await self.networks.vision(x[P.X].to(dev), t, cond, x[P.POSE].to(dev))
        return [to_pb(P.VELOCITY, v.float().contiguous())]

    def _emit(self, job: Job) -> Callable[[str, Any], None]:
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL

        def emit(kind: str, value: Any) -> None:
            if kind == "end":
                return
            try:
                self._leave(job)
                answer(kind, value)
            except Exception:  # noqa: BLE001 - on the batcher's thread: one answer that fails (its stream
                # gone) must not fail the round, and with it every other request in the batch
                log.exception(f"{self.branch} could not answer a request")

        def answer(kind: str, value: Any) -> None:
            if kind == "item":
                job.sender.send(pb_utils.InferenceResponse(output_tensors=value), flags=final)
            elif isinstance(value, Cancelled):
                self.metrics.outcome("cancelled")
                message = f"{P.SAMPLING_CANCELLED}: {self.branch} sampling stopped ({value})"
                job.sender.send(error(message, code("CANCELLED")), flags=final)
            else:
                self.metrics.outcome("error")
                log.error(f"{self.branch} {job.kind} failed", error=repr(value)[:300])
                message = f"{self.branch} {job.kind} failed: {value}"[:MAX_ERROR_CHARS]
                job.sender.send(error(message, pb_utils.TritonError.INTERNAL), flags=final)
            if kind == "item":
                self.metrics.outcome("ok")

        return emit

    def _leave(self, job: Job) -> None:
        with self.lock:
            self.jobs.pop(id(job), None)
            if job.ticket is not None:
                self.tickets.pop(job.ticket, None)
            n = len(self.jobs)
            if not n:
                self.cores.set_busy(False)
        self.metrics.in_flight(n)

    # -- execute: read, check, hand over ---------------------------------------------------------------
    def _cancel(self, request, sender) -> None:
        """A CANCEL request: the sampling it names stops at its next diffusion step (answered empty
        at once, whether or not the sampling is still here)."""
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL
        t = self._tensor(request, P.CANCEL, (1,), torch.int64)
        with self.lock:
            for ticket in t[:, 0].tolist():
                job = self.tickets.get(int(ticket))
                if job is not None:
                    job.cancel = True
        sender.send(pb_utils.InferenceResponse(output_tensors=[]), flags=final)

    def _admit(self, request, sender):
        """The request's job and its coroutine; raises InvalidArgument / CondMiss."""
        threads = self._threads(request)
        if pb_utils.get_input_tensor_by_name(request, P.SAMPLER) is not None:
            plan, x = self._read_sample(request)
            job = Job(sender, threads, x[P.TICKET], kind="sampling")
            x = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in x.items()}
            return job, self._sample(job, plan, x)
        x = {k: v.clone() for k, v in self._read_evaluation(request).items()}
        job = Job(sender, threads)
        return job, self._evaluate(job, x)

    def execute(self, requests):
        final = pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL
        for r in requests:
            sender = r.get_response_sender()
            try:
                if pb_utils.get_input_tensor_by_name(r, P.CANCEL) is not None:
                    self._cancel(r, sender)
                    continue
                job, work = self._admit(r, sender)
            except InvalidArgument as e:
                self.metrics.outcome("invalid")
                sender.send(error(str(e)), flags=final)
                continue
            except CondMiss as e:  # not the client's fault: the orchestrator resends with COND
                sender.send(error(str(e), code("UNAVAILABLE")), flags=final)
                continue
            except Exception as e:  # noqa: BLE001 - this request fails, the others in the batch go on
                log.exception(f"{self.branch} could not read a request")
                self.metrics.outcome("error")
                sender.send(error(f"{self.branch}: {e}"[:MAX_ERROR_CHARS], pb_utils.TritonError.INTERNAL), flags=final)
                continue
            with self.lock:
                full = len(self.jobs) >= self.max_queue
                if not full:
                    self.jobs[id(job)] = job
                    self.cores.set_busy(True)
                    if job.ticket is not None:
                        self.tickets[job.ticket] = job
                n = len(self.jobs)
            if full:
                cast(Any, work).close()  # never started
                self.metrics.outcome("rejected")
                message = (
                    f"{P.BRANCH_BUSY}: {self.name} holds {n} requests, the most it takes "
                    f"(branch_max_queue={self.max_queue}); retry later"
                )
                sender.send(error(message, code("UNAVAILABLE")), flags=final)
                continue
            self.metrics.in_flight(n)
            self.batcher.add(once(work), self._emit(job))
        return None
