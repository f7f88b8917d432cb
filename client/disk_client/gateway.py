"""Clients of the DISK-Serve HTTP gateway: :class:`GatewayClient` (sync) and
:class:`AsyncGatewayClient` (asyncio), streaming rollouts over Server-Sent Events into typed steps."""

from __future__ import annotations

import base64
import io
import itertools
import json
import time
from dataclasses import dataclass, field
from typing import AsyncIterator, Callable, Iterator, Optional

import httpx
import numpy as np


class GatewayError(RuntimeError):
    def __init__(self, status: int, kind: str, message: str):
        super().__init__(f"{status} {kind}: {message}")
        self.status, self.kind, self.message = status, kind, message


@dataclass
class Step:
    """One streamed rollout step for every sample."""

    step: int
    frames: np.ndarray  # uint8 [B, H, W, 3]
    poses: np.ndarray  # float32 [B, 15, 3]
    summaries: list  # per sample {"trajectory": {...}, "vision": {...}}: pass back as seed_states
    evaluations: dict
    decisions: dict
    raw: dict = field(repr=False, default_factory=dict)

    @classmethod
    def from_doc(cls, doc: dict) -> "Step":
        from PIL import Image

        frames = np.stack([np.asarray(Image.open(io.BytesIO(base64.b64decode(f))).convert("RGB")) for f in doc["frames"]])
        return cls(doc["step"], frames, np.asarray(doc["poses"], np.float32), doc["summaries"],
                   doc["evaluations"], doc["decisions"], doc)


class _SSE:
    """An incremental Server-Sent Events reader: feed it lines, it returns each complete event."""

    def __init__(self) -> None:
        self.event, self.data = None, []

    def feed(self, line: str) -> Optional[tuple[str, dict]]:
        if line.startswith("event: "):
            self.event = line[7:]
        elif line.startswith("data: "):
            self.data.append(line[6:])
        elif not line and self.event is not None:
            out = (self.event, json.loads("\n".join(self.data)))
            self.event, self.data = None, []
            return out
        return None

    def close(self) -> Optional[tuple[str, dict]]:
        return self.feed("")


def _step_of(event: str, doc: dict) -> Optional[Step]:
    """A ``frame`` event as a :class:`Step`; an ``error`` event raised; other events skipped."""
    if event == "frame":
        return Step.from_doc(doc)
    if event == "error":
        raise GatewayError(200, doc.get("kind", "midway"), doc["message"])
    return None


def _raise_for(r: httpx.Response) -> None:
    if r.status_code >= 400:
        try:
            err = r.json()["error"]
            raise GatewayError(r.status_code, err["kind"], err["message"])
        except (ValueError, KeyError):
            raise GatewayError(r.status_code, "http", r.text) from None


class GatewayClient:
    def __init__(self, url: str, api_key: Optional[str] = None, timeout: float = 300.0):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=url, headers=headers, timeout=timeout)

    def stream_rollout(self, **request) -> Iterator[Step]:
        """POST /v1/rollouts and yield the steps as they arrive (the request's fields as keywords:
        steps, seed, batch, scenario_seed, session_id, seed_states, trace, disk={...})."""
        with self.http.stream("POST", "/v1/rollouts", json={**request, "stream": True}) as r:
            if r.status_code >= 400:
                r.read()
                _raise_for(r)
            sse = _SSE()
            for line in itertools.chain(r.iter_lines(), [""]):  # "" ends a last unterminated event
                got = sse.feed(line)
                step = got and _step_of(*got)
                if step is not None:
                    yield step

    def rollout(self, **request) -> list[Step]:
        r = self.http.post("/v1/rollouts", json={**request, "stream": False})
        _raise_for(r)
        return [Step.from_doc(d) for d in r.json()["steps"]]

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200

    def wait_ready(self, timeout_s: float, alive: Optional[Callable[[], bool]] = None, poll_s: float = 0.3) -> bool:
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
    def __init__(self, url: str, api_key: Optional[str] = None, timeout: float = 300.0):
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.AsyncClient(base_url=url, headers=headers, timeout=timeout)

    async def stream_rollout(self, **request) -> AsyncIterator[Step]:
        async with self.http.stream("POST", "/v1/rollouts", json={**request, "stream": True}) as r:
            if r.status_code >= 400:
                await r.aread()
                _raise_for(r)
            sse = _SSE()
            async for line in r.aiter_lines():
                got = sse.feed(line)
                step = got and _step_of(*got)
                if step is not None:
                    yield step
            got = sse.close()
            step = got and _step_of(*got)
            if step is not None:
                yield step

    async def rollout(self, **request) -> list[Step]:
        r = await self.http.post("/v1/rollouts", json={**request, "stream": False})
        _raise_for(r)
        return [Step.from_doc(d) for d in r.json()["steps"]]

    async def ready(self) -> bool:
        return (await self.http.get("/readyz")).status_code == 200

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()
