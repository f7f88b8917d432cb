"""The gateway's two backends behind one interface.

- :class:`EmbeddedBackend`: the in-process rollout service; each rollout step runs in a worker
  thread so the event loop keeps serving; cancellation is polled between diffusion steps.
- :class:`TritonBackend` (:mod:`disk.gateway.triton_backend`): gRPC streaming to ``disk_rollout``
  with tritonclient's asyncio client,
  over one or several Triton servers (a static list, or found by DNS): fewest active rollouts first,
  health probes on channels of their own, a server that is down is skipped, and a rollout that
  failed before its first frame is retried on another server. Sessions work across servers because
  every step's summaries travel back to the client (and the gateway passes a session's last
  summaries explicitly when it has them).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import AsyncGenerator, Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from typing import TYPE_CHECKING, cast

from disk_client.protocol import RolloutRequest
from disk_client.step import Step

from ..logs import get_logger
from ..sessions import SessionStore

# the engine's modules (disk.service, disk.orchestration) import torch: the embedded backend imports
# them where it runs, so that the gateway in front of Triton loads no torch
if TYPE_CHECKING:
    from ..driving import DriveHost
    from ..orchestration.batching import Batcher
    from ..service import RolloutService

log = get_logger("disk.gateway.backends")  # the Triton backend logs under the same name


class BackendUnavailable(RuntimeError):
    """No server could take the rollout (the gateway answers 503)."""


class BackendFailure(RuntimeError):
    """A server failed the rollout (it went away, or the rollout failed on it)."""


class BackendEvents:
    """What a backend reports besides its rollouts (the gateway's metrics count them)."""

    def failover(self, server: str, reason: str) -> None:
        """A rollout failed on ``server`` before its first frame (another server takes it if one is left)."""

    def server_state(self, server: str, up: bool) -> None:
        """``server`` was found up, or down, against its last known state."""

    def cancelled(self) -> None:
        """A rollout was cancelled because its client went away."""

    def server_left(self, server: str) -> None:
        """``server`` left the pool (discovery no longer lists it): its per-server series end."""


class Backend:
    name = "backend"
    sessions: SessionStore | None = None  # where the backend keeps its sessions' summaries
    events: BackendEvents = BackendEvents()  # the gateway sets its metrics here

    async def ready(self) -> bool:
        raise NotImplementedError

    def stream(
        self, req: RolloutRequest, frames, poses, cancelled: threading.Event, tenant: str = ""
    ) -> AsyncGenerator[Step, None]:
        """The rollout's steps, each a :class:`~disk_client.step.Step`: the typed wire event (its
        ``frames`` and ``trajectory`` None) with the frames and the trajectory as arrays beside it, as
        Triton's ``STEP`` output carries them; the gateway serialises it once, in its answer. A
        session's summaries are kept in ``tenant``'s namespace of :attr:`sessions` (the gateway's
        caller: the digest of its API key)."""
        raise NotImplementedError

    async def start(self) -> None:
        """Called in the serving event loop before the first request."""

    # -- driving sessions (disk.driving)
    drive_problem: str | None = "this backend does not drive sessions"

    def drive_session(self, owner: str, tenant: str):
        """One connection's hold of a driving session (:class:`disk.driving.DriveSession`'s methods:
        ``open``, ``attach``, ``step``, ``close``, ``renew``, ``leave``, and ``drive``: the session
        held, or None); ``owner`` names the connection, ``tenant`` its API key."""
        raise NotImplementedError

    def server_states(self) -> dict[str, bool | None]:
        """Each backend server and whether it is up (``None``: not known yet)."""
        return {}

    async def close(self) -> None:
        pass


class EmbeddedBackend(Backend):
    """The in-process engine. Every torch call of the backend (building the service, preparing a
    request, each rollout step) runs on one engine thread. With a second thread calling torch every
    step was about 2x slower on a 2-core machine (2.4 s against 1.05 s): it fits libgomp throttling
    its spin-waits once there are more OpenMP threads than cores (with OMP_WAIT_POLICY=PASSIVE
    every step is that slow).

    ``batching`` (the setting of that name, default on): concurrent rollouts advance together and
    each diffusion step evaluates the computing samples of all of them in one network call
    (:mod:`disk.orchestration.batching`). Off: concurrent rollouts take turns on the engine thread
    step by step (the serial engine)."""

    name = "embedded"

    def __init__(self, service: RolloutService, executor: Executor | None = None, batching: bool | None = None) -> None:
        from ..orchestration.batching import Batcher, BatchingNetworks

        self.service = service
        self._drive_host: DriveHost | None = None
        self.batching = service.settings.batching if batching is None else batching
        if service.settings.render_process and service.render_worker is None:
            from ..world.worker import RenderPool

            # the serial engine serves one rollout step at a time: renders side by side would only
            # take its core
            size = service.settings.render_workers if self.batching else 1
            service.render_worker = RenderPool(size, service.settings.render_timeout_s)
        if self.batching:
            if executor is not None and not isinstance(executor, Batcher):
                raise ValueError("executor: the batching engine runs on a Batcher")
            self._executor: Executor = executor or Batcher()
            if not isinstance(service.engine.networks, BatchingNetworks):
                service.engine.networks = BatchingNetworks(service.engine.networks)
        else:
            self._executor = executor or ThreadPoolExecutor(max_workers=1, thread_name_prefix="disk-engine")
        if self.batching and service.settings.share_cores:
            # the render takes a core while it runs: the batched engine leaves it that one (the
            # serial engine's job is a whole rollout step, far longer than a render)
            cast("Batcher", self._executor).share_cores(service.rendering.is_set)

    @classmethod
    def build(cls, make_service: Callable[[], RolloutService]) -> EmbeddedBackend:
        """The backend with its service made on the engine thread (loading a model runs torch too).
        The thread is a :class:`~disk.orchestration.batching.Batcher`, which with ``batching`` off
        runs the serial engine's steps as a plain one-thread executor."""
        from ..orchestration.batching import Batcher, BatchStats

        executor = Batcher()
        service = executor.submit(make_service).result()
        executor.stats = BatchStats()  # the engine stats count serving, not loading the model
        return cls(service, executor)

    @property
    def sessions(self) -> SessionStore:  # type: ignore[override]  # a read-only view of the service's store
        return self.service.sessions

    drive_problem = None

    def drive_session(self, owner: str, tenant: str):
        return self.drive_host.session(owner, tenant)

    @property
    def drive_host(self):
        """The :class:`~disk.driving.DriveHost` of this backend (made at first use): drives keep their
        state in the drive store of the settings (memory, or Redis at ``session_url``); their context
        is rendered off the engine thread and encoded on it, their steps batched with the rollouts'."""
        if self._drive_host is None:
            from ..drive_store import drive_store_of
            from ..driving import DriveHost, DriveService

            drives = DriveService(self.service)

            async def start(msg, session_id, frames, poses):
                import torch

                f = None if frames is None else torch.from_numpy(frames)
                p = None if poses is None else torch.from_numpy(poses)
                own = f is not None
                ctx = await self.service.acontext(drives.request(msg, own), f, p)
                loop = asyncio.get_running_loop()
                return await loop.run_in_executor(self._executor, drives.start, msg, session_id, *ctx, own)

            async def run(drive, plan):
                cancelled = threading.Event()

                async def one(stop):
                    yield await drives.astep(drive, plan, cancelled=stop)

                try:
                    async for result in self._steps(one, cancelled):
                        return result
                finally:
                    cancelled.set()
                raise RuntimeError("the driven step gave no result")

            self._drive_host = DriveHost(drives, drive_store_of(self.service.settings), start, run)
        return self._drive_host

    async def ready(self) -> bool:
        return True

    async def stream(
        self, req, frames, poses, cancelled: threading.Event, tenant: str = ""
    ) -> AsyncGenerator[Step, None]:
        import torch

        from disk_client.protocol import StepTrace

        from ..orchestration.trace import step_event, step_trace

        loop = asyncio.get_running_loop()
        f = None if frames is None else torch.from_numpy(frames)
        p = None if poses is None else torch.from_numpy(poses)
        # the session store is called here, on its own threads with its timeout and breaker, never
        # on the engine thread that every rollout shares (a hung Redis would stall them all); first,
        # as the Triton backend does, so that a store that is down costs no render
        sessions, session = self.service.sessions, req.session_id
        stored = None
        if req.seed_states is None and session is not None:
            stored = await sessions.aget(session, tenant)  # SessionsUnavailable: 503
        # raises InvalidRequest; a scenario is rendered off the engine's thread (numpy), which
        # would otherwise stall every rollout it serves (a batch stands still meanwhile)
        from ..world.worker import RenderTimeout

        try:
            ctx_frames, ctx_poses = await self.service.acontext(req, f, p)
        except RenderTimeout as e:  # the render process hung: this request is refused, the next gets a new one
            raise BackendUnavailable(str(e)) from e
        state = await loop.run_in_executor(self._executor, self.service.start, req, ctx_frames, ctx_poses, stored)

        def rollout(stop: Callable[[], bool]):
            return self.service.astream(req, state, cancelled=stop, keep_session=False)

        async for result in self._steps(rollout, cancelled):
            if session is not None:
                await sessions.aput(session, result.seed_states(), tenant)
            event = step_event(result, req.session_id)
            if req.trace:
                event.trace = StepTrace.model_validate(step_trace(req.disk, result, req.trace_sample))
            yield Step(result.frames.numpy(), result.trajectory.numpy(), event)

    def _steps(self, make: Callable[[Callable[[], bool]], AsyncGenerator], cancelled: threading.Event):
        """The results of the rollout steps of ``make(stop)`` (an async generator of the engine's,
        ``stop`` its cancel test), run by the batched or the serial engine."""
        return self._batched(make, cancelled) if self.batching else self._serial(make, cancelled)

    async def _serial(self, make, cancelled: threading.Event):
        """Each rollout step on the engine thread when the stream asks for it."""
        from ..orchestration import run_sync

        loop = asyncio.get_running_loop()
        agen = make(cancelled.is_set)

        def next_step():
            try:
                return run_sync(agen.__anext__())
            except StopAsyncIteration:
                return None

        while True:
            result = await loop.run_in_executor(self._executor, next_step)
            if result is None:
                return
            yield result

    async def _batched(self, make, cancelled: threading.Event):
        """The rollout in the batcher; its steps come back through a queue. A stream closed early
        (the client went away) stops the rollout at its next diffusion step."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()
        gone = threading.Event()

        def emit(kind, value):
            with contextlib.suppress(RuntimeError):  # the event loop closed: nobody listens
                loop.call_soon_threadsafe(queue.put_nowait, (kind, value))

        def stop() -> bool:
            return cancelled.is_set() or gone.is_set()

        batcher = cast("Batcher", self._executor)  # batching runs on a Batcher
        # at most stream_buffer_steps steps wait for a client that reads slower than they come;
        # then the rollout pauses in the batcher (the batch goes on without it)
        rollout = batcher.add(make(stop), emit, window=self.service.settings.stream_buffer_steps)
        try:
            while True:
                kind, value = await queue.get()
                if kind == "end":
                    return
                if kind == "error":
                    raise value
                batcher.taken(rollout)
                yield value
        finally:
            gone.set()
            batcher.drop(rollout)

    def engine_stats(self) -> dict | None:
        """Where the engine thread's time went (``BatchStats.summary``): merged batch sizes per
        network, time in network calls, in submitted work (preparing requests; with batching off
        also the serial engine's rollout steps) and idle; ``None`` without a batcher."""
        from ..orchestration.batching import Batcher

        ex = self._executor
        return {"batching": self.batching, **ex.stats.summary()} if isinstance(ex, Batcher) else None

    async def close(self) -> None:
        stats = self.engine_stats()
        if stats is not None:
            log.info("engine stats", engine=stats)
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._drive_host is not None:
            self._drive_host.store.close()
        if self.service.render_worker is not None:
            self.service.render_worker.close()
