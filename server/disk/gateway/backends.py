"""The gateway's two backends behind one interface.

- :class:`EmbeddedBackend`: the in-process rollout service; each rollout step runs in a worker
  thread so the event loop keeps serving; cancellation is polled between diffusion steps.
- :class:`TritonBackend`: gRPC streaming to ``disk_rollout`` with tritonclient's asyncio client,
  over one or several Triton servers: fewest active rollouts first, a server that is down is
  skipped, and a rollout that failed before its first frame is retried on another server. Sessions
  work across servers because every step's summaries travel back to the client (and the gateway
  passes a session's last summaries explicitly when it has them).
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass
from concurrent.futures import ThreadPoolExecutor
from typing import AsyncIterator, Callable, Optional

import numpy as np

from ..orchestration import Cancelled, run_sync
from ..orchestration.trace import step_info, step_trace
from ..schemas import RolloutRequest, SeedState
from ..service import InvalidRequest, RolloutService
from ..sessions import SessionStore
from ..triton import protocol as P


@dataclass
class StepEvent:
    step: int
    frames: np.ndarray  # uint8 [B, H, W, 3]
    trajectory: np.ndarray  # float32 [B, T, 3]
    info: dict
    trace: Optional[dict] = None


class BackendUnavailable(RuntimeError):
    """No server could take the rollout (the gateway answers 503)."""


class BackendFailure(RuntimeError):
    """A server failed the rollout (it went away, or the rollout failed on it)."""


class Backend:
    name = "backend"

    async def ready(self) -> bool:
        raise NotImplementedError

    def stream(self, req: RolloutRequest, frames, poses, cancelled: threading.Event) -> AsyncIterator[StepEvent]:
        raise NotImplementedError

    async def close(self) -> None:
        pass


class EmbeddedBackend(Backend):
    """The in-process engine. Every torch call of the backend (building the service, preparing a
    request, each rollout step) runs on one engine thread, and concurrent rollouts take turns on it
    step by step. With a second thread calling torch every step was about 2x slower on a 2-core
    machine (2.4 s against 1.05 s): it fits libgomp throttling its spin-waits once there are more
    OpenMP threads than cores (with OMP_WAIT_POLICY=PASSIVE every step is that slow)."""

    name = "embedded"

    def __init__(self, service: RolloutService, executor: Optional[ThreadPoolExecutor] = None) -> None:
        self.service = service
        self._executor = executor or ThreadPoolExecutor(max_workers=1, thread_name_prefix="disk-engine")

    @classmethod
    def build(cls, make_service: Callable[[], RolloutService]) -> "EmbeddedBackend":
        """The backend with its service made on the engine thread (loading a model runs torch too)."""
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="disk-engine")
        return cls(executor.submit(make_service).result(), executor)

    async def ready(self) -> bool:
        return True

    async def stream(self, req, frames, poses, cancelled: threading.Event) -> AsyncIterator[StepEvent]:
        import torch

        loop = asyncio.get_running_loop()

        def on_engine(fn, *args):
            return loop.run_in_executor(self._executor, fn, *args)

        f = None if frames is None else torch.from_numpy(frames)
        p = None if poses is None else torch.from_numpy(poses)
        state = await on_engine(self.service.prepare, req, f, p)  # raises InvalidRequest
        agen = self.service.astream(req, state, cancelled=cancelled.is_set)

        def next_step():
            try:
                return run_sync(agen.__anext__())
            except StopAsyncIteration:
                return None

        while True:
            result = await on_engine(next_step)
            if result is None:
                return
            yield StepEvent(
                step=result.step,
                frames=result.frames.numpy(),
                trajectory=result.trajectory.numpy(),
                info=step_info(result, req.session_id),
                trace=step_trace(req.disk, result, req.trace_sample) if req.trace else None,
            )

    async def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def _flat_settings(req: RolloutRequest, seed_states: Optional[list[SeedState]]) -> dict:
    """The request as the flat settings of ``disk_rollout`` (the DISK settings beside the others)."""
    fields = set(RolloutRequest.model_fields) - {"disk", "seed_states"}  # not a RolloutBody's extras
    # only what the client set: the server's defaults are the same, and a client context must not
    # arrive with scenario fields (the orchestrator refuses that combination)
    flat = req.model_dump(include=fields, exclude_none=True, exclude_unset=True)
    flat.update(req.disk.model_dump(by_alias=True, exclude_none=True))
    if seed_states is not None:
        flat["seed_states"] = [s.model_dump() for s in seed_states]
    return flat


class TritonBackend(Backend):
    name = "triton"

    def __init__(self, urls: list[str], sessions: Optional[SessionStore] = None, step_timeout_s: float = 300.0) -> None:
        if not urls:
            raise ValueError("triton_urls: at least one Triton address is needed")
        import tritonclient.grpc.aio as grpcaio

        self._aio = grpcaio
        self.urls = list(urls)
        self._clients: dict = {}
        self._loop = None
        self.active = {u: 0 for u in self.urls}
        self.sessions = sessions or SessionStore()
        self.step_timeout_s = step_timeout_s  # a server that sends no step for this long has failed

    def client(self, url: str):
        """The asyncio gRPC client of ``url``, made in the running event loop (grpc.aio channels
        belong to the loop they were made in)."""
        loop = asyncio.get_running_loop()
        if loop is not self._loop:
            self._clients, self._loop = {}, loop
        if url not in self._clients:
            self._clients[url] = self._aio.InferenceServerClient(url)
        return self._clients[url]

    async def _up(self, url: str) -> bool:
        try:
            client = self.client(url)
            # the server up is not enough: its rollout model must be loaded too
            return bool(await asyncio.wait_for(client.is_server_ready(), timeout=2)) and \
                bool(await asyncio.wait_for(client.is_model_ready(P.ROLLOUT_MODEL), timeout=2))
        except Exception:  # noqa: BLE001 - any failure means not ready
            # a fresh channel next time: a channel that saw the server go away waits out gRPC's
            # reconnect back-off, so a restarted server would be found late
            client = self._clients.pop(url, None)
            if client is not None:
                try:
                    await client.close()
                except Exception:  # noqa: BLE001
                    pass
            return False

    async def ready(self) -> bool:
        return any(await asyncio.gather(*(self._up(u) for u in self.urls)))

    async def stream(self, req, frames, poses, cancelled: threading.Event) -> AsyncIterator[StepEvent]:
        seed_states = req.seed_states
        if seed_states is None and req.session_id is not None:
            seed_states = self.sessions.get(req.session_id)
            if seed_states is not None and len(seed_states) != (req.batch if frames is None else frames.shape[0]):
                seed_states = None
        flat = _flat_settings(req, seed_states)
        tried: list[str] = []
        last_error: Optional[Exception] = None
        for url in sorted(self.urls, key=lambda u: self.active[u]):
            if not await self._up(url):
                tried.append(f"{url} (down)")
                continue
            got_frame = False
            self.active[url] += 1
            try:
                async for event in self._stream_one(url, flat, frames, poses, cancelled):
                    got_frame = True
                    if req.session_id is not None:
                        self.sessions.put(req.session_id, [SeedState(**s) for s in event.info["seed_states"]])
                    yield event
                return
            except InvalidRequest:
                raise
            except Exception as e:  # noqa: BLE001 - failover only before the first frame
                if got_frame:
                    raise
                last_error = e
                tried.append(f"{url} ({e})")
            finally:
                self.active[url] -= 1
        raise BackendUnavailable(f"no Triton server could run the rollout: {'; '.join(tried) or last_error}")

    async def _stream_one(self, url, flat, frames, poses, cancelled) -> AsyncIterator[StepEvent]:
        from disk_client.triton import RolloutError, astream_rollout

        steps = astream_rollout(self.client(url), flat, frames, poses)
        try:
            while True:
                try:
                    step = await asyncio.wait_for(steps.__anext__(), self.step_timeout_s)
                except StopAsyncIteration:
                    return
                except asyncio.TimeoutError:
                    raise BackendFailure(f"Triton at {url}: no rollout step within {self.step_timeout_s:g} s") from None
                yield StepEvent(step=step.step, frames=step.frames, trajectory=step.trajectory, info=step.info, trace=step.trace)
                if cancelled.is_set():
                    raise Cancelled("the client went away")
        except RolloutError as e:
            if e.invalid:
                raise InvalidRequest(str(e).removeprefix(P.INVALID_PREFIX)) from e
            raise BackendFailure(f"Triton at {url}: {e}") from e
        finally:
            await steps.aclose()  # cancels the rollout on the server if it is still running

    async def close(self) -> None:
        for c in self._clients.values():
            await c.close()
        self._clients = {}
