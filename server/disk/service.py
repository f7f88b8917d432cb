"""The transport-neutral rollout service: validate a :class:`RolloutRequest`, build its context
(a built-in scenario or the client's own frames and poses), seed it (explicit summaries, else the
session's), and run its rollout steps with the engine, keeping the session's summaries.

The Triton orchestrator (networks by BLS) and the gateway's embedded backend (networks in process)
both serve requests through this one class.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import AsyncGenerator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Literal

import torch

from disk_client.protocol import RolloutRequest, SeedState, conflicting_scenario_fields

from .models.base import WorldModel
from .orchestration import Cancelled, Networks, RolloutEngine, RolloutState, StepResult
from .service_rules import InvalidRequest, choose_seed_states
from .sessions import MemorySessionStore, SessionStore
from .settings import Settings, get_settings

if TYPE_CHECKING:
    from .world.worker import RenderPool


class Rendering:
    """How many scenario renders are in progress (a context manager around each); :meth:`is_set`
    while any is."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._n = 0

    def __enter__(self) -> Rendering:
        with self._lock:
            self._n += 1
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._n -= 1

    def is_set(self) -> bool:
        return self._n > 0


class RolloutService:
    def __init__(
        self,
        model: WorldModel,
        networks: Networks | None = None,
        settings: Settings | None = None,
        sessions: SessionStore | None = None,
    ) -> None:
        self.model = model
        self.engine = RolloutEngine(model, networks)
        self.settings = settings or get_settings()
        # the render threads (see acontext): one, or one per child of render_worker
        self._render_threads = 1
        self._renderer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="disk-render")
        self._render_worker: RenderPool | None = None
        # while any scenario renders (in a child or here), it takes a core from the engine (see
        # Batcher.share_cores)
        self.rendering = Rendering()
        self.sessions = (
            sessions
            if sessions is not None
            else MemorySessionStore(
                self.settings.session_ttl_s,
                self.settings.max_sessions,
                max_per_tenant=self.settings.max_sessions_per_key,
            )
        )

    @property
    def render_worker(self) -> RenderPool | None:
        """Child processes that render scenarios (the settings render_process and render_workers;
        the gateway's embedded backend sets them); None renders them in this process. The service
        renders on as many threads as the children (``size``; one without): each child one request
        at a time, and renders in this process in turn (numpy under the GIL: side by side they
        would all end late)."""
        return self._render_worker

    @render_worker.setter
    def render_worker(self, worker: RenderPool | None) -> None:
        self._render_worker = worker
        threads = getattr(worker, "size", 1)  # a RenderPool; one thread without (or a single RenderWorker)
        if threads != self._render_threads:
            old = self._renderer
            self._renderer = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="disk-render")
            self._render_threads = threads
            old.shutdown(wait=False)

    @staticmethod
    def scene_seeds(req: RolloutRequest) -> list[int]:
        """The world scenes' seeds of a request without a client context (sample b: scene base + b)."""
        base = req.seed if req.scenario_seed is None else req.scenario_seed
        return [base + b for b in range(req.batch)]

    def scenes(self, req: RolloutRequest) -> list:
        """The world scenes of a request without a client context (:meth:`scene_seeds`)."""
        from .world import make_scenes

        try:
            return make_scenes(self.scene_seeds(req), self.model.codec.image_size, req.scenario)
        except ValueError as e:
            raise InvalidRequest(f"scenario: {e}") from e

    def _scenario(self, req: RolloutRequest) -> tuple[torch.Tensor, torch.Tensor]:
        """A request's scenario context: rendered by :attr:`render_worker` when there is one (the same
        function on the same arguments), else here."""
        from .world import scene_contexts

        args = (self.scene_seeds(req), self.model.codec.image_size, self.model.context_frames, req.scenario)
        try:
            with self.rendering:
                render = scene_contexts if self.render_worker is None else self.render_worker.render
                frames, poses = render(*args)
        except ValueError as e:
            raise InvalidRequest(f"scenario: {e}") from e
        return torch.from_numpy(frames), torch.from_numpy(poses)

    def prepare(
        self, req: RolloutRequest, frames: torch.Tensor | None = None, poses: torch.Tensor | None = None
    ) -> RolloutState:
        """Validate ``req`` against the service limits and build its rollout state
        (:meth:`context`, then :meth:`start`)."""
        return self.start(req, *self.context(req, frames, poses))

    def context(
        self, req: RolloutRequest, frames: torch.Tensor | None = None, poses: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Validate ``req`` against the service limits; its context: the client's ``frames`` and
        ``poses``, else its scenario's, rendered (no network: a caller may run this off the
        engine's thread)."""
        s = self.settings
        if req.steps > s.max_rollout_steps:
            raise InvalidRequest(f"steps: must be <= {s.max_rollout_steps} (max_rollout_steps) (got {req.steps})")
        if (frames is None) != (poses is None):
            raise InvalidRequest("frames and poses: pass both (the client's own context) or neither (a scenario)")
        if frames is not None and conflicting_scenario_fields(req):
            raise InvalidRequest(
                f"{', '.join(conflicting_scenario_fields(req))}: cannot be combined with a client "
                "context (the frames and poses replace the built-in scenario)"
            )
        if frames is None:
            if req.batch > s.max_batch:
                raise InvalidRequest(f"batch: must be <= {s.max_batch} (max_batch) (got {req.batch})")
            frames, poses = self._scenario(req)
        elif frames.dim() >= 1 and frames.shape[0] > s.max_batch:
            raise InvalidRequest(f"frames: batch must be <= {s.max_batch}, got {frames.shape[0]}")
        batch = frames.shape[0] if frames.dim() else 0
        if not 0 <= req.trace_sample < max(batch, 1):
            raise InvalidRequest(f"trace_sample: must be in [0, {batch - 1}], got {req.trace_sample}")
        if req.seed_states is not None and len(req.seed_states) != batch:
            raise InvalidRequest(f"seed_states: expected {batch} entries (one per sample), got {len(req.seed_states)}")
        assert poses is not None  # both or neither, checked above; a scenario gives both
        problem = self.engine.networks.policy_problem(req.disk)
        if problem is not None:
            raise InvalidRequest(f"disk.policy: {problem}")
        return frames, poses

    async def acontext(
        self, req: RolloutRequest, frames: torch.Tensor | None = None, poses: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`context` on one of the service's render threads, off the caller's event loop and
        engine thread. A scenario's render is numpy that holds the GIL most of the time (0.05-0.2 s a
        sample on tiny), so renders in this process take turns: side by side, requests that arrive
        together would all finish rendering together, at the end, where in turn the first can start
        while the next renders. With :attr:`render_worker`, as many render side by side as it has
        children."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._renderer, self.context, req, frames, poses)

    def start(
        self,
        req: RolloutRequest,
        frames: torch.Tensor,
        poses: torch.Tensor,
        stored: list[SeedState] | None | Literal["ask"] = "ask",
    ) -> RolloutState:
        """The rollout state of a validated request and its :meth:`context` (encodes the
        context: the engine's work). ``stored``: the session's summaries, fetched by the caller
        (the gateway does so off the engine thread, with :meth:`SessionStore.aget`); ``"ask"``: this
        method reads them from :attr:`sessions` itself."""
        batch = frames.shape[0] if frames.dim() else 0
        if stored == "ask":
            stored = None
            if req.seed_states is None and req.session_id is not None:
                stored = self.sessions.get(req.session_id)
        seed_states = choose_seed_states(req, batch, stored)
        seeds = [req.seed + b for b in range(batch)]
        try:
            return self.engine.start(frames, poses, seeds, seed_states=seed_states, start_step=req.start_step)
        except ValueError as e:
            raise InvalidRequest(str(e)) from e

    async def astream(
        self,
        req: RolloutRequest,
        state: RolloutState,
        cancelled: Callable[[], bool] | None = None,
        keep_session: bool = True,
    ) -> AsyncGenerator[StepResult, None]:
        """The rollout steps of ``req``; raises :class:`Cancelled` when ``cancelled()`` turns true.
        With ``keep_session`` each step's summaries go to :attr:`sessions` here (off: the caller
        keeps them, as the gateway does off the engine thread)."""
        for _ in range(req.steps):
            if cancelled is not None and cancelled():
                raise Cancelled("cancelled between rollout steps")
            result = await self.engine.astep(state, req.disk, cancelled=cancelled)
            if keep_session and req.session_id is not None:
                self.sessions.put(req.session_id, result.seed_states())
            yield result
