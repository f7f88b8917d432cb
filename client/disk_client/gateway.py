"""Clients of the DISK-Serve HTTP gateway: :class:`GatewayClient` (sync) and
:class:`AsyncGatewayClient` (asyncio), streaming rollouts over Server-Sent Events (read by
``httpx-sse``) into :class:`~disk_client.step.Step`, the events parsed by the wire models of
:mod:`disk_client.protocol`."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Callable, Iterator

import httpx
from httpx_sse import aconnect_sse, connect_sse

from .protocol import SSE, ErrorBody, ErrorEvent, RolloutResult, StepEvent
from .step import Step

__all__ = ["AsyncGatewayClient", "GatewayClient", "GatewayError", "Step"]


class GatewayError(RuntimeError):
    def __init__(self, status: int, kind: str, message: str):
        super().__init__(f"{status} {kind}: {message}")
        self.status, self.kind, self.message = status, kind, message


def _step_of(event: str, data: str) -> Step | None:
    """A ``frame`` event as a :class:`Step`; an ``error`` event raised; other events skipped."""
    if event == "frame":
        return Step.from_event(StepEvent.model_validate_json(data))
    if event == "error":
        err = ErrorEvent.model_validate_json(data)
        raise GatewayError(200, err.kind, err.message)
    return None


def _raise_for(r: httpx.Response) -> None:
    if r.status_code >= 400:
        try:
            err = ErrorBody.model_validate_json(r.content).error
        except ValueError:
            raise GatewayError(r.status_code, "http", r.text) from None
        raise GatewayError(r.status_code, err.kind, err.message)


class GatewayClient:
    def __init__(self, url: str, api_key: str | None = None, timeout: float = 300.0):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=url, headers=headers, timeout=timeout)

    def stream_rollout(self, **request) -> Iterator[Step]:
        """POST /v1/rollouts and yield the steps as they arrive (the request's fields as keywords:
        steps, seed, batch, scenario_seed, session_id, seed_states, trace, disk={...})."""
        with connect_sse(
            self.http, "POST", "/v1/rollouts", json={**request, "stream": True}, headers={"Accept": SSE}
        ) as source:
            if source.response.status_code >= 400:
                source.response.read()
                _raise_for(source.response)
            for sse in source.iter_sse():
                step = _step_of(sse.event, sse.data)
                if step is not None:
                    yield step

    def rollout(self, **request) -> list[Step]:
        r = self.http.post("/v1/rollouts", json={**request, "stream": False})
        _raise_for(r)
        return [Step.from_event(e) for e in RolloutResult.model_validate_json(r.content).steps]

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200

    def wait_ready(self, timeout_s: float, alive: Callable[[], bool] | None = None, poll_s: float = 0.3) -> bool:
        """Polls ``/readyz`` until it answers 200 (True), ``timeout_s`` passes or ``alive()`` (e.g.
        the gateway's process still running) turns False (False); unreachable counts as not ready."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.ready():
                    return True
            except httpx.HTTPError:
                pass
            if (alive is not None and not alive()) or time.monotonic() > deadline:
                return False
            time.sleep(poll_s)

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class AsyncGatewayClient:
    def __init__(self, url: str, api_key: str | None = None, timeout: float = 300.0):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.AsyncClient(base_url=url, headers=headers, timeout=timeout)

    async def stream_rollout(self, **request) -> AsyncIterator[Step]:
        async with aconnect_sse(
            self.http, "POST", "/v1/rollouts", json={**request, "stream": True}, headers={"Accept": SSE}
        ) as source:
            if source.response.status_code >= 400:
                await source.response.aread()
                _raise_for(source.response)
            async for sse in source.aiter_sse():
                step = _step_of(sse.event, sse.data)
                if step is not None:
                    yield step

    async def rollout(self, **request) -> list[Step]:
        r = await self.http.post("/v1/rollouts", json={**request, "stream": False})
        _raise_for(r)
        return [Step.from_event(e) for e in RolloutResult.model_validate_json(r.content).steps]

    async def ready(self) -> bool:
        return (await self.http.get("/readyz")).status_code == 200

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()
