"""Clients of the DISK-Serve HTTP gateway: :class:`GatewayClient` (sync) and
:class:`AsyncGatewayClient` (asyncio), streaming rollouts over Server-Sent Events (read by
``httpx-sse``) into :class:`~disk_client.step.Step`, the events parsed by the wire models of
:mod:`disk_client.protocol`.

Both send a refused request again under a :class:`RetryPolicy`: a gateway at its concurrency limit
answers 429 with ``Retry-After``, and one without a backend (or session store) answers 503, both
before any rollout ran; a connection refused or reset before anything of the answer arrived is
retried too. A stream that has delivered an event is never retried: a rollout midway is not
idempotent (the caller has steps it would see again). The errors raised
(:class:`~disk_client.errors.GatewayError`) carry the status, the gateway's error kind, its request
id, its Retry-After and how many attempts were made."""

from __future__ import annotations

import asyncio
import logging
import math
import random
import time
from collections.abc import AsyncIterator, Callable, Iterator

import httpx
from httpx_sse import aconnect_sse, connect_sse
from pydantic import Field
from pydantic.dataclasses import dataclass

from .errors import GatewayConnectionError, GatewayError
from .protocol import SSE, ErrorBody, ErrorEvent, RolloutResult, StepEvent
from .step import Step

__all__ = [
    "AsyncGatewayClient",
    "GatewayClient",
    "GatewayConnectionError",
    "GatewayError",
    "RetryPolicy",
    "Step",
]

log = logging.getLogger(__name__)

# the transport failures after which nothing of the answer has reached the client (a read timeout
# is not one: the gateway took the request and may be running the rollout)
TRANSPORT_ERRORS = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.ReadError,
    httpx.WriteError,
    httpx.RemoteProtocolError,
)

# called before each retry with the error that caused it (its ``attempts`` so far) and the pause
OnRetry = Callable[[GatewayError, float], None]


@dataclass(frozen=True)
class RetryPolicy:
    """When a refused request is sent again. After the ``n``-th failed attempt (``n`` = 1, 2, ...)
    the client pauses ``min(max_backoff_s, backoff_s * 2 ** (n - 1))`` seconds, with ``jitter``
    drawn uniformly between 0 and that ("full jitter": clients refused together do not all come
    back together), and at least the gateway's ``Retry-After`` where it named one. No attempt
    starts once ``deadline_s`` seconds have passed since the first began (nor is a pause started
    that would end after it): the last error is raised instead, its ``attempts`` set. The deadline
    also bounds how long an attempt may take to connect; it never cuts an answer in progress."""

    attempts: int = Field(default=5, ge=1, le=100, description="times a request is sent at most (1: never retried)")
    backoff_s: float = Field(
        default=0.5, ge=0, le=60, description="pause before the first retry, doubled for each next one"
    )
    max_backoff_s: float = Field(default=8.0, ge=0, le=600, description="the longest pause between attempts")
    deadline_s: float = Field(
        default=60.0, gt=0, le=86400, description="seconds after the first attempt that no retry starts"
    )
    jitter: bool = Field(default=True, description="draw each pause uniformly from 0 to its backoff")

    def pause(self, failed: int, retry_after: float | None = None) -> float:
        """The pause after the ``failed``-th failed attempt."""
        backoff = min(self.max_backoff_s, self.backoff_s * 2 ** (failed - 1))
        if self.jitter:
            backoff = random.uniform(0.0, backoff)
        return backoff if retry_after is None else max(retry_after, backoff)


class _Tries:
    """The attempts of one request: counts them and, after a failed one, decides whether the next is
    made and after what pause."""

    def __init__(self, policy: RetryPolicy, on_retry: OnRetry | None) -> None:
        self.policy, self.on_retry = policy, on_retry
        self.start = time.monotonic()
        self.made = 0

    def timeout(self, timeout: httpx.Timeout) -> httpx.Timeout:
        """The client's timeouts with connecting bounded by what is left of the deadline."""
        left = max(0.0, self.policy.deadline_s - (time.monotonic() - self.start))
        connect = left if timeout.connect is None else min(timeout.connect, left)
        return httpx.Timeout(connect=connect, read=timeout.read, write=timeout.write, pool=timeout.pool)

    def pause_after(self, err: GatewayError) -> float | None:
        """The pause before the next attempt, or None where none is to be made (the caller raises
        ``err``): the error is not one to retry (an ``error`` event of a started stream never is),
        the attempts are used up, or the next could not start before the deadline."""
        err.attempts = self.made
        p = self.policy
        if not err.retryable or self.made >= p.attempts:
            return None
        pause = p.pause(self.made, err.retry_after)
        if time.monotonic() - self.start + pause > p.deadline_s:
            return None
        log.info("attempt %d of %d failed (%s); retrying in %.2f s", self.made, p.attempts, err, pause)
        if self.on_retry is not None:
            self.on_retry(err, pause)
        return pause


def _retry_after(value: str | None) -> float | None:
    """``Retry-After`` in seconds (the gateway sends whole seconds); None where it is absent or not
    a number (the HTTP-date form is not honoured: the gateway never sends it)."""
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return None
    return max(0.0, seconds) if math.isfinite(seconds) else None


def _step_of(event: str, data: str, request_id: str | None) -> Step | None:
    """A ``frame`` event as a :class:`Step`; an ``error`` event raised; other events skipped."""
    if event == "frame":
        return Step.from_event(StepEvent.model_validate_json(data))
    if event == "error":
        err = ErrorEvent.model_validate_json(data)
        raise GatewayError(200, err.kind, err.message, request_id=request_id)
    return None


def _raise_for(r: httpx.Response) -> None:
    """A refusal (status >= 400, its body read) as a :class:`GatewayError`."""
    if r.status_code >= 400:
        meta = {"request_id": r.headers.get("x-request-id"), "retry_after": _retry_after(r.headers.get("retry-after"))}
        try:
            err = ErrorBody.model_validate_json(r.content).error
        except ValueError:
            raise GatewayError(r.status_code, "http", r.text, **meta) from None
        raise GatewayError(r.status_code, err.kind, err.message, **meta)


def _unreachable(e: httpx.HTTPError) -> GatewayConnectionError:
    return GatewayConnectionError(None, "connection", f"{type(e).__name__}: {e}")


class GatewayClient:
    """``retry``: when refused requests are sent again (default :class:`RetryPolicy`'s; ``RetryPolicy(attempts=1)``
    never retries); ``on_retry``: called before each retry (the error and the pause)."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 300.0,
        retry: RetryPolicy | None = None,
        on_retry: OnRetry | None = None,
    ):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=url, headers=headers, timeout=timeout)
        self.retry, self.on_retry = retry or RetryPolicy(), on_retry

    def stream_rollout(self, **request) -> Iterator[Step]:
        """POST /v1/rollouts and yield the steps as they arrive (the request's fields as keywords:
        steps, seed, batch, scenario_seed, session_id, seed_states, trace, disk={...}). Retried
        under :attr:`retry` until the first event arrives, never after."""
        tries = _Tries(self.retry, self.on_retry)
        while True:
            tries.made += 1
            delivered = False
            try:
                with connect_sse(
                    self.http,
                    "POST",
                    "/v1/rollouts",
                    json={**request, "stream": True},
                    headers={"Accept": SSE},
                    timeout=tries.timeout(self.http.timeout),
                ) as source:
                    if source.response.status_code >= 400:
                        source.response.read()
                        _raise_for(source.response)
                    request_id = source.response.headers.get("x-request-id")
                    for sse in source.iter_sse():
                        delivered = True
                        step = _step_of(sse.event, sse.data, request_id)
                        if step is not None:
                            yield step
                return
            except GatewayError as e:
                if (pause := tries.pause_after(e)) is None:
                    raise
            except TRANSPORT_ERRORS as e:
                if delivered:
                    raise
                err = _unreachable(e)
                if (pause := tries.pause_after(err)) is None:
                    raise err from e
            time.sleep(pause)

    def rollout(self, **request) -> list[Step]:
        """The whole rollout in one answer (``"stream": false``); retried under :attr:`retry`
        until the answer's headers arrive, never after."""
        tries = _Tries(self.retry, self.on_retry)
        while True:
            tries.made += 1
            answered = False
            try:
                post = self.http.stream(
                    "POST", "/v1/rollouts", json={**request, "stream": False}, timeout=tries.timeout(self.http.timeout)
                )
                with post as r:
                    answered = True
                    r.read()
                    _raise_for(r)
                    return [Step.from_event(e) for e in RolloutResult.model_validate_json(r.content).steps]
            except GatewayError as e:
                if (pause := tries.pause_after(e)) is None:
                    raise
            except TRANSPORT_ERRORS as e:
                if answered:
                    raise
                err = _unreachable(e)
                if (pause := tries.pause_after(err)) is None:
                    raise err from e
            time.sleep(pause)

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
    """The asyncio twin of :class:`GatewayClient` (the same ``retry`` and ``on_retry``)."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 300.0,
        retry: RetryPolicy | None = None,
        on_retry: OnRetry | None = None,
    ):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.AsyncClient(base_url=url, headers=headers, timeout=timeout)
        self.retry, self.on_retry = retry or RetryPolicy(), on_retry

    async def stream_rollout(self, **request) -> AsyncIterator[Step]:
        """See :meth:`GatewayClient.stream_rollout`."""
        tries = _Tries(self.retry, self.on_retry)
        while True:
            tries.made += 1
            delivered = False
            try:
                async with aconnect_sse(
                    self.http,
                    "POST",
                    "/v1/rollouts",
                    json={**request, "stream": True},
                    headers={"Accept": SSE},
                    timeout=tries.timeout(self.http.timeout),
                ) as source:
                    if source.response.status_code >= 400:
                        await source.response.aread()
                        _raise_for(source.response)
                    request_id = source.response.headers.get("x-request-id")
                    async for sse in source.aiter_sse():
                        delivered = True
                        step = _step_of(sse.event, sse.data, request_id)
                        if step is not None:
                            yield step
                return
            except GatewayError as e:
                if (pause := tries.pause_after(e)) is None:
                    raise
            except TRANSPORT_ERRORS as e:
                if delivered:
                    raise
                err = _unreachable(e)
                if (pause := tries.pause_after(err)) is None:
                    raise err from e
            await asyncio.sleep(pause)

    async def rollout(self, **request) -> list[Step]:
        """See :meth:`GatewayClient.rollout`."""
        tries = _Tries(self.retry, self.on_retry)
        while True:
            tries.made += 1
            answered = False
            try:
                post = self.http.stream(
                    "POST", "/v1/rollouts", json={**request, "stream": False}, timeout=tries.timeout(self.http.timeout)
                )
                async with post as r:
                    answered = True
                    await r.aread()
                    _raise_for(r)
                    return [Step.from_event(e) for e in RolloutResult.model_validate_json(r.content).steps]
            except GatewayError as e:
                if (pause := tries.pause_after(e)) is None:
                    raise
            except TRANSPORT_ERRORS as e:
                if answered:
                    raise
                err = _unreachable(e)
                if (pause := tries.pause_after(err)) is None:
                    raise err from e
            await asyncio.sleep(pause)

    async def ready(self) -> bool:
        return (await self.http.get("/readyz")).status_code == 200

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()
